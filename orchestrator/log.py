"""Logging set-up: rich on a terminal, plain unpadded lines otherwise.

What the console handler shows (the run's own log file keeps everything):
- tracebacks only with `-v`: a failed run is one line naming the run and the cause;
- an INFO message identical to one already shown is not shown again (e.g. "dataset ..." once per
  trial of a tuning session).
"""

from __future__ import annotations

import logging

from rich.console import Console
from rich.logging import RichHandler

# One console for logs, tables and progress bars, on stderr so that `--format csv > file` stays clean.
console = Console(stderr=True)
stdout_console = Console()

_THIRD_PARTY = ("mlflow", "optuna", "alembic", "urllib3", "matplotlib", "PIL", "httpx")
_state = {"verbose": False}


class _ConsoleFilter(logging.Filter):
    """Drops an INFO line already shown (the console only)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno == logging.INFO:
            text = record.getMessage()
            if text in self.seen:
                return False
            self.seen.add(text)
        return True


class _Formatter(logging.Formatter):
    """The console's lines: the traceback only with `-v` (a run's log file keeps it either way)."""

    def __init__(self, fmt: str, *, tracebacks: bool) -> None:
        super().__init__(fmt)
        self.tracebacks = tracebacks

    def formatException(self, ei) -> str:  # noqa: N802 (logging's name)
        # "" leaves record.exc_text empty, so other handlers still format the traceback themselves.
        return super().formatException(ei) if self.tracebacks else ""


def _handler(*, verbose: bool) -> logging.Handler:
    handler: logging.Handler
    if console.is_terminal:
        handler = RichHandler(console=console, show_path=False, show_time=False, markup=False)
        fmt = "%(message)s"
    else:
        # Piped or redirected: no terminal width, so no padding or wrapping either.
        handler = logging.StreamHandler(console.file)
        fmt = "%(levelname)s %(message)s"
    handler.setFormatter(_Formatter(fmt, tracebacks=verbose))
    handler.addFilter(_ConsoleFilter())
    return handler


def setup_logging(*, quiet: bool = False, verbose: bool = False) -> None:
    """Root logging to the console: DEBUG with verbose, WARNING when quiet, else INFO."""
    verbose = verbose or _state["verbose"]  # `-v` before the command wins over a command's --quiet
    _state["verbose"] = verbose
    level = logging.DEBUG if verbose else (logging.WARNING if quiet else logging.INFO)
    logging.basicConfig(level=level, format="%(message)s", handlers=[_handler(verbose=verbose)], force=True)
    # Third-party loggers are chatty at INFO; keep ours.
    for name in _THIRD_PARTY:
        logging.getLogger(name).setLevel(max(level, logging.WARNING))
