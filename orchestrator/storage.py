"""Resolve a `--storage URL` to an Optuna storage for the work queue (and tuning).

- none: a journal file under the tracking folder, `<mlruns>/queue/<study>.journal` for the work
  queue and `<mlruns>/queue/<study>.tune.journal` for tuning (so that optuna-dashboard, opened on
  the tuning file, shows tuning studies only, never the queue's bookkeeping): safe for several
  processes on one machine, needs no server, has no heartbeat (the queue adds a lease).
- `postgresql://...`: RDBStorage with a heartbeat, so a dead worker's trial goes stale and is
  handed to another worker; the way to spread one study over machines.
- `sqlite://...`: refused for parallel workers (SQLite locks the whole file: "database is locked").
- a path ending in `.journal` (or `journal:///path`): an explicit journal file.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

import optuna
from optuna.storages import RDBStorage
from optuna.storages.journal import JournalFileBackend, JournalStorage

from orchestrator.errors import UserError
from orchestrator.uri import is_sqlite
from orchestrator.workers import GRACE_S, HEARTBEAT_S

DEFAULT_QUEUE_DIR = Path("mlruns") / "queue"
# The user attrs that say what a queued trial is; a re-queued copy keeps these and nothing else
# (not the dead worker's lease, which would make the copy look stale the moment it is popped).
CORE_ATTRS = ("config_hash", "row", "seed", "config")


class StorageError(UserError):
    """A --storage URL that is malformed, of an unsupported kind, or unreachable."""


@dataclass(frozen=True)
class QueueStorage:
    storage: optuna.storages.BaseStorage
    kind: Literal["journal", "rdb"]
    url: str  # what to pass to `i2ploc study work --storage` / optuna-dashboard
    heartbeat_s: int | None  # native heartbeat (RDB); None: the queue's own lease file
    grace_s: int


TUNE_JOURNAL_SUFFIX = ".tune.journal"
Purpose = Literal["queue", "tune"]


def default_journal_path(study: str, *, root: Path | None = None, purpose: Purpose = "queue") -> Path:
    """The default journal of a study's work queue, or of its tuning (a file of its own)."""
    return (root or DEFAULT_QUEUE_DIR) / (f"{study}{TUNE_JOURNAL_SUFFIX}" if purpose == "tune" else f"{study}.journal")


def open_storage(
    url: str | None,
    *,
    study: str,
    parallel: bool = True,
    queue_dir: Path | None = None,
    heartbeat_s: int = HEARTBEAT_S,
    grace_s: int = GRACE_S,
    purpose: Purpose = "queue",
) -> QueueStorage:
    """The storage a study's queue (or tuning) lives in; one-line StorageError for a bad or unreachable URL."""
    if url is None or not url.strip():
        return _journal(default_journal_path(study, root=queue_dir, purpose=purpose), grace_s=grace_s)
    url = url.strip()
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme in ("", "journal", "file") or url.endswith(".journal"):
        path = Path(parts.path if scheme else url)
        if scheme and parts.netloc:  # journal://host/path is not a thing: a journal is a local file
            raise StorageError(f"--storage {url!r}: a journal file is local; write journal:///abs/path.journal")
        if not path.name:
            raise StorageError(f"--storage {url!r}: no journal file name")
        return _journal(path, grace_s=grace_s)
    if is_sqlite(url):
        if parallel:
            raise StorageError(
                f"--storage {url!r}: SQLite cannot be shared by parallel workers (\"database is locked\"); "
                "leave --storage out for a local journal file, or use postgresql://user@host/db across machines"
            )
        return _rdb(url, kind="rdb", heartbeat_s=heartbeat_s, grace_s=grace_s)
    if scheme in ("postgresql", "postgres") or scheme.startswith("postgresql+"):
        if not parts.hostname or not parts.path.strip("/"):
            raise StorageError(f"--storage {url!r}: expected postgresql://user[:password]@host[:port]/database")
        if scheme in ("postgres", "postgresql"):
            # Name the driver we ship (psycopg2-binary): SQLAlchemy 2.1 defaults to psycopg 3,
            # which is not installed. "postgres://" is a common spelling SQLAlchemy refuses.
            url = "postgresql+psycopg2" + url[len(scheme):]
        return _rdb(url, kind="rdb", heartbeat_s=heartbeat_s, grace_s=grace_s)
    raise StorageError(
        f"--storage {url!r}: unsupported scheme {scheme!r}; use postgresql://user@host/db, "
        "a .journal file path, or leave it out for the default journal file"
    )


def _journal(path: Path, *, grace_s: int) -> QueueStorage:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        storage = JournalStorage(JournalFileBackend(str(path)))
    except OSError as err:
        raise StorageError(f"--storage {path}: cannot open the journal file ({err.strerror})") from None
    return QueueStorage(storage=storage, kind="journal", url=str(path), heartbeat_s=None, grace_s=grace_s)


def _rdb(url: str, *, kind: Literal["journal", "rdb"], heartbeat_s: int, grace_s: int) -> QueueStorage:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # heartbeat is "experimental"
            storage = _make_rdb(url, heartbeat_s=heartbeat_s, grace_s=grace_s)
    except Exception as err:  # sqlalchemy / psycopg2 raise many kinds; all mean "cannot use this URL"
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise StorageError(f"--storage {_redact(url)}: cannot connect ({first})") from None
    return QueueStorage(storage=storage, kind=kind, url=url, heartbeat_s=heartbeat_s, grace_s=grace_s)


def _make_rdb(url: str, *, heartbeat_s: int, grace_s: int) -> RDBStorage:
    return RDBStorage(
        url,
        engine_kwargs={"pool_pre_ping": True, "connect_args": {"connect_timeout": 10}},
        heartbeat_interval=heartbeat_s,
        grace_period=grace_s,
        heartbeat_stale_trial_callback=requeue_copy,  # a stale trial comes back as a WAITING copy
    )


def _redact(url: str) -> str:
    parts = urlsplit(url)
    if parts.password:
        return url.replace(f":{parts.password}@", ":***@")
    return url


def requeue_copy(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
    """A stale trial (its worker died) comes back as a WAITING copy with the same run."""
    keep = {k: trial.user_attrs[k] for k in CORE_ATTRS if k in trial.user_attrs}
    if keep:
        study.enqueue_trial(params={}, user_attrs={**keep, "attempt": int(trial.user_attrs.get("attempt", 1)) + 1})
