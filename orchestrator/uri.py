"""Tracking-store URIs: which store is in use and where a local SQLite store keeps its files.

The one place that parses `sqlite:///...` (tracking, `i2ploc ui`, `i2ploc demo`, the queue
storage's refusal of SQLite all ask here). No mlflow import: the CLI reads it at no cost.
"""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_TRACKING_URI = "sqlite:///mlruns/mlflow.db"
SQLITE_PREFIX = "sqlite:///"


def tracking_uri() -> str:
    """`MLFLOW_TRACKING_URI` when set (e.g. a shared `mlflow server`), else the embedded SQLite store."""
    return os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI


def is_sqlite(uri: str) -> bool:
    """Any SQLite URL (`sqlite://`, `sqlite:///`, `sqlite+pysqlite:///`...)."""
    return uri.strip().lower().startswith("sqlite")


def sqlite_path(uri: str) -> Path | None:
    """The database file of a `sqlite:///path` URI (relative or absolute), else None."""
    return Path(uri[len(SQLITE_PREFIX):]) if uri.startswith(SQLITE_PREFIX) else None


def is_remote(uri: str) -> bool:
    """A tracking server (http / https) rather than a store this process opens itself."""
    return uri.startswith(("http://", "https://"))


def artifact_root(uri: str) -> Path | None:
    """Where artifacts of a local SQLite store live (`<db folder>/artifacts`); None otherwise."""
    db = sqlite_path(uri)
    return None if db is None else db.parent / "artifacts"


def absolute(uri: str) -> str:
    """The URI with a relative SQLite path made absolute (so a command using it works from anywhere)."""
    db = sqlite_path(uri)
    return uri if db is None or db.is_absolute() else SQLITE_PREFIX + str(db.resolve())
