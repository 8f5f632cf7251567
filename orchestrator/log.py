"""Logging set-up: rich on a terminal, plain unpadded lines otherwise.

What the console handler shows (the run's own log file keeps everything):
- records carrying a traceback only with `-v`: a failed run is one line naming the run and the
  cause, printed by whoever caught the exception;
- an INFO message identical to one already shown is not shown again (e.g. "dataset ..." once per
  trial of a tuning session).
"""

from __future__ import annotations

import logging
import os

from rich.console import Console
from rich.logging import RichHandler

# One console for logs, tables and progress bars, on stderr so that `--format csv > file` stays clean.
console = Console(stderr=True)
stdout_console = Console()

_THIRD_PARTY = ("mlflow", "optuna", "alembic", "urllib3", "matplotlib", "PIL", "httpx")
_state = {"verbose": False}


class _ConsoleFilter(logging.Filter):
    """The console only: drops an INFO line already shown, and (unless verbose) a record that
    carries a traceback: whoever caught the exception reports it on one line (the CLI for `train`
    and `eval`, the launcher's summary for a study's runs), the traceback stays in the run's log."""

    def __init__(self, *, verbose: bool) -> None:
        super().__init__()
        self.verbose = verbose
        self.seen: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and not self.verbose:
            return False
        if record.levelno == logging.INFO:
            text = record.getMessage()
            if text in self.seen:
                return False
            self.seen.add(text)
        return True


def _handler(*, verbose: bool) -> logging.Handler:
    handler: logging.Handler
    if console.is_terminal:
        handler = RichHandler(console=console, show_path=False, show_time=False, markup=False)
        fmt = "%(message)s"
    else:
        # Piped or redirected: no terminal width, so no padding or wrapping either.
        handler = logging.StreamHandler(console.file)
        fmt = "%(levelname)s %(message)s"
    handler.setFormatter(logging.Formatter(fmt))
    handler.addFilter(_ConsoleFilter(verbose=verbose))
    return handler


def setup_logging(*, quiet: bool = False, verbose: bool = False) -> None:
    """Root logging to the console: DEBUG with verbose, WARNING when quiet, else INFO."""
    verbose = verbose or _state["verbose"]  # `-v` before the command wins over a command's --quiet
    _state["verbose"] = verbose
    level = logging.DEBUG if verbose else (logging.WARNING if quiet else logging.INFO)
    logging.basicConfig(level=level, format="%(message)s", handlers=[_handler(verbose=verbose)], force=True)
    # Third-party loggers are chatty at INFO; keep ours. MLflow sets its own level and handler when
    # it is imported (after this runs, in the commands): its variable tells it which level.
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "DEBUG" if verbose else "WARNING")
    # OpenCV prints its own warnings on stderr (e.g. for a corrupt PNG the caller reports anyway).
    os.environ.setdefault("OPENCV_LOG_LEVEL", "INFO" if verbose else "FATAL")
    for name in _THIRD_PARTY:
        logging.getLogger(name).setLevel(max(level, logging.WARNING))
