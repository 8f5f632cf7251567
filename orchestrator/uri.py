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


# The stores MLflow 3 opens itself: its SQLAlchemy dialects (with an optional `+driver`) and a
# tracking server. The old file store (a bare path or file:) is refused by MLflow 3 unless opted in.
_DB_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql")
_SERVER_SCHEMES = ("http", "https", "databricks")


def check_tracking_uri(uri: str, *, source: str = "MLFLOW_TRACKING_URI") -> None:
    """UserError (one line) for a tracking URI no store can open: an unknown scheme, or a SQLite
    path that is a folder or lies under a file. Pure (no network, nothing written): the CLI calls it
    before any work; whether a server answers is tracking.check_reachable's."""
    from orchestrator.errors import UserError

    text = uri.strip()
    scheme, sep, _ = text.partition("://")
    base = scheme.lower().partition("+")[0]
    hint = ("expected sqlite:///path/to/mlflow.db, http(s)://host:port of an `mlflow server`, or a "
            "postgresql:// / mysql:// / mssql:// database URL")
    if not sep and text.lower() != "databricks":
        raise UserError(f"{source} {uri!r}: not a URL ({hint})")
    if base not in _DB_SCHEMES + _SERVER_SCHEMES:
        raise UserError(f"{source} {uri!r}: unsupported scheme {scheme!r} ({hint})")
    db = sqlite_path(text)
    if db is None:
        return
    if str(db) in ("", ":memory:"):
        raise UserError(f"{source} {uri!r}: names no database file ({hint})")
    if db.is_dir():
        raise UserError(f"{source} {uri!r}: {db} is a folder, not a database file (e.g. {SQLITE_PREFIX}{db / 'mlflow.db'})")
    parent = db.parent
    while not parent.exists() and parent.parent != parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"{source} {uri!r}: {parent} is a file, so {db} cannot be created")


def artifact_root(uri: str) -> Path | None:
    """Where artifacts of a local SQLite store live (`<db folder>/artifacts`); None otherwise."""
    db = sqlite_path(uri)
    return None if db is None else db.parent / "artifacts"


def absolute(uri: str) -> str:
    """The URI with a relative SQLite path made absolute (so a command using it works from anywhere)."""
    db = sqlite_path(uri)
    return uri if db is None or db.is_absolute() else SQLITE_PREFIX + str(db.resolve())


def project_root(uri: str | None = None) -> Path:
    """The folder run folders are recorded relative to (the `i2ploc.run_dir` tag): for a local SQLite
    store the project folder holding it (`<root>/mlruns/mlflow.db`; a store outside an `mlruns`
    folder: the store's own folder), else the working directory. A moved or copied project folder
    then resolves its runs' folders inside itself, never in the folder it was copied from."""
    db = sqlite_path(uri or tracking_uri())
    if db is None:
        return Path.cwd()
    folder = db.resolve().parent
    return folder.parent if folder.name == Path(DEFAULT_TRACKING_URI[len(SQLITE_PREFIX):]).parent.name else folder


def portable_path(path: Path, *, root: Path) -> str:
    """`path` relative to `root` when it lies inside it (POSIX separators), else absolute."""
    resolved = Path(path).resolve()
    try:
        return resolved.relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(resolved)


def resolve_portable(text: str, *, root: Path) -> Path:
    """Inverse of portable_path; an absolute path (tags written before relative ones) stays as it is."""
    path = Path(text)
    return path if path.is_absolute() else root / path
