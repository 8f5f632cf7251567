"""Resolve a `--storage URL` to an Optuna storage for the work queue (and tuning).

The work queue and tuning never share a namespace, so that optuna-dashboard, opened on the
tuning storage (or on the one URL given to both), shows tuning studies only, never the queue's
bookkeeping (whose trials carry no result: runs' metrics live in MLflow).

- none: journal files under the tracking folder, `<mlruns>/queue/<study>.queue.journal` for the
  work queue and `<mlruns>/queue/<study>.tune.journal` for tuning: safe for several processes on
  one machine, need no server, have no heartbeat (the queue adds a lease).
- a path ending in `.journal` (or `journal:///path`): an explicit journal file. Tuning uses it as
  given; the work queue uses its sibling `<stem>.queue.journal` (`X.journal`, `X.tune.journal`
  and `X.queue.journal` all name the queue `X.queue.journal`).
- `postgresql://...`: RDBStorage with a heartbeat, so a dead worker's trial goes stale and is
  handed to another worker; the way to spread one study over machines. Tuning uses the URL's
  default schema (what optuna-dashboard opens), the work queue the schema `i2ploc_queue` of the
  same database (created on first use).
- `sqlite://...`: refused for parallel workers (SQLite locks the whole file: "database is locked").

Stores of earlier versions kept the queue beside tuning (`<study>.journal`, or the public schema):
a tuning storage that still holds a queue study (`study:<name>`) is named in a warning, with the
command that removes it; the new queue is rebuilt from MLflow on the next `study run` (the old
default queue file `<study>.journal` is no longer read and can be deleted).
"""

from __future__ import annotations

import logging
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

log = logging.getLogger(__name__)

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
QUEUE_JOURNAL_SUFFIX = ".queue.journal"
QUEUE_SCHEMA = "i2ploc_queue"  # PostgreSQL: the work queue's schema beside the URL's default one (tuning)
QUEUE_STUDY_PREFIX = "study:"  # the work queue's Optuna study names (orchestrator.queue.queue_name)
Purpose = Literal["queue", "tune"]


def default_journal_path(study: str, *, root: Path | None = None, purpose: Purpose = "queue") -> Path:
    """The default journal of a study's work queue, or of its tuning (a file of its own)."""
    return (root or DEFAULT_QUEUE_DIR) / f"{study}{TUNE_JOURNAL_SUFFIX if purpose == 'tune' else QUEUE_JOURNAL_SUFFIX}"


def queue_journal(path: Path) -> Path:
    """The work queue's journal for a journal path given to --storage: its `.queue.journal` sibling."""
    name = path.name
    for suffix in (QUEUE_JOURNAL_SUFFIX, TUNE_JOURNAL_SUFFIX, ".journal"):
        if name.endswith(suffix) and len(name) > len(suffix):
            return path.with_name(name[: -len(suffix)] + QUEUE_JOURNAL_SUFFIX)
    return path.with_name(name + QUEUE_JOURNAL_SUFFIX)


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
    if url is None:
        return _journal(default_journal_path(study, root=queue_dir, purpose=purpose), grace_s=grace_s)
    if not url.strip():  # an unset shell variable, not a choice: never silently the local journal
        raise StorageError(f"--storage {url!r}: empty; leave --storage out for the local journal file")
    url = url.strip()
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme in ("", "journal", "file") or url.endswith(".journal"):
        path = Path(parts.path if scheme else url)
        if scheme and parts.netloc:  # journal://host/path is not a thing: a journal is a local file
            raise StorageError(f"--storage {url!r}: a journal file is local; write journal:///abs/path.journal")
        if not path.name:
            raise StorageError(f"--storage {url!r}: no journal file name")
        if purpose == "tune" and path.name.endswith(QUEUE_JOURNAL_SUFFIX):
            raise StorageError(f"--storage {url!r}: a work queue's journal; give the tuning journal (or X.journal)")
        return _journal(queue_journal(path) if purpose == "queue" else path, grace_s=grace_s)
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
        return _rdb(url, kind="rdb", heartbeat_s=heartbeat_s, grace_s=grace_s,
                    schema=QUEUE_SCHEMA if purpose == "queue" else None)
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


def _rdb(url: str, *, kind: Literal["journal", "rdb"], heartbeat_s: int, grace_s: int,
         schema: str | None = None) -> QueueStorage:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # heartbeat is "experimental"
            storage = _make_rdb(url, heartbeat_s=heartbeat_s, grace_s=grace_s, schema=schema)
    except Exception as err:  # sqlalchemy / psycopg2 raise many kinds; all mean "cannot use this URL"
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise StorageError(f"--storage {_redact(url)}: cannot connect ({first})") from None
    return QueueStorage(storage=storage, kind=kind, url=url, heartbeat_s=heartbeat_s, grace_s=grace_s)


def _make_rdb(url: str, *, heartbeat_s: int, grace_s: int, schema: str | None) -> RDBStorage:
    connect_args: dict[str, object] = {"connect_timeout": 10}
    if schema is not None:  # every unqualified table name (Optuna's) resolves in this schema only
        create_schema(url, schema=schema)
        connect_args["options"] = f"-c search_path={schema}"
    return RDBStorage(
        url,
        engine_kwargs={"pool_pre_ping": True, "connect_args": connect_args},
        heartbeat_interval=heartbeat_s,
        grace_period=grace_s,
        heartbeat_stale_trial_callback=requeue_copy,  # a stale trial comes back as a WAITING copy
    )


def create_schema(url: str, *, schema: str) -> None:
    """CREATE SCHEMA IF NOT EXISTS, safe when several workers start at once (PostgreSQL can report a
    duplicate for two concurrent IF NOT EXISTS: the schema then exists, which is all we need)."""
    import sqlalchemy as sa
    from sqlalchemy.pool import NullPool

    engine = sa.create_engine(url, poolclass=NullPool, connect_args={"connect_timeout": 10})
    try:
        try:
            with engine.begin() as conn:
                conn.execute(sa.text(f'CREATE SCHEMA IF NOT EXISTS "{schema}"'))
        except (sa.exc.IntegrityError, sa.exc.ProgrammingError):
            with engine.connect() as conn:
                found = conn.execute(sa.text("SELECT 1 FROM pg_namespace WHERE nspname = :s"), {"s": schema}).first()
            if found is None:
                raise
    finally:
        engine.dispose()


def warn_old_queue(qs: QueueStorage) -> list[str]:
    """Queue studies an earlier version left in this tuning storage (optuna-dashboard lists them):
    named in a warning with the command that removes them. Returns their names."""
    try:
        names = [s.study_name for s in qs.storage.get_all_studies() if s.study_name.startswith(QUEUE_STUDY_PREFIX)]
    except Exception:  # a check for the user's benefit; the storage's own errors surface on real use
        return []
    for name in names:
        log.warning("%s holds %r, a work queue of an earlier i2ploc version (optuna-dashboard lists it as a study); "
                    "the queue now lives apart; remove it with: optuna delete-study --storage %s --study-name %s",
                    _redact(qs.url), name, _redact(qs.url), name)
    return names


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
