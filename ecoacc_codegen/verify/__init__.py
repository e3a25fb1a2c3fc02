"""Checks of the exported C: footprint, golden data, closed loops, FMUs, and running it."""
