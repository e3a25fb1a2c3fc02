"""Studies across configurations (vehicles), each a documented command with a figure."""
