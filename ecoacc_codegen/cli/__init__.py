"""Command-line interface: ``ecoacc`` and its subcommands."""
