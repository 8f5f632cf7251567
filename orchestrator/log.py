"""Logging set-up: rich on the terminal, plain lines when quiet or not a terminal."""

from __future__ import annotations

import logging

from rich.console import Console
from rich.logging import RichHandler

# One console for logs, tables and progress bars, on stderr so that `--format csv > file` stays clean.
console = Console(stderr=True)
stdout_console = Console()


def setup_logging(*, quiet: bool = False, verbose: bool = False) -> None:
    level = logging.DEBUG if verbose else (logging.WARNING if quiet else logging.INFO)
    handler = RichHandler(console=console, show_path=False, show_time=False, markup=False)
    logging.basicConfig(level=level, format="%(message)s", handlers=[handler], force=True)
    # Third-party loggers are chatty at INFO; keep ours.
    for name in ("mlflow", "optuna", "alembic", "urllib3", "matplotlib", "PIL"):
        logging.getLogger(name).setLevel(max(level, logging.WARNING))
