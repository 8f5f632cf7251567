"""The `i2ploc` command line: one typer sub-app per command group, composed in main.py."""
