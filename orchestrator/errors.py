"""Errors a user can cause. The CLI prints their message once, on one line, and exits with 2.

Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class UserError(Exception):
    """A problem with the user's input: a bad config value, a missing file, a wrong URL."""


class ConfigError(UserError):
    """A config, study file or `--set` override that does not validate."""


class DataError(UserError):
    """A dataset file that is missing, unreadable or malformed (the message names the file)."""


class StopRun(Exception):
    """Raised by an epoch callback to end a run early (e.g. an Optuna pruner said so).

    `status` is the MLflow status the run ends with, `reason` is recorded as a tag.
    """

    def __init__(self, *, status: str = "KILLED", reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason
