"""The thin MLflow layer: the only module that imports mlflow.

Store: `MLFLOW_TRACKING_URI` when set (e.g. a shared `mlflow server`), else the embedded
`sqlite:///mlruns/mlflow.db` with artifacts under `mlruns/artifacts` (MLflow 3 refuses the old
file store). Hierarchy: experiment = study (or a plain `train` experiment), parent run = study
launch / tune session, child run = one training run (tag `mlflow.parentRunId`).

Step metrics are buffered and written with one `MlflowClient.log_batch` call per flush: a single
`log_metric` costs about 10 ms on SQLite, which at a step every ~50 ms would be a 20% overhead.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import urllib.parse
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Protocol

# MLflow 3 phones home (usage telemetry) from threads it starts at import and joins at exit, with
# 1 s timeouts: off here (offline machines, nothing leaves the host unasked); a user may opt in by
# setting the variable to false. Before the first mlflow import: the client reads it then.
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

from mlflow import MlflowClient  # noqa: E402  (after the telemetry switch above)
from mlflow.entities import Metric, Param, RunTag  # noqa: E402
from mlflow.exceptions import MlflowException  # noqa: E402
from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT  # noqa: E402

from orchestrator import tags as T  # noqa: E402
from orchestrator.errors import UserError  # noqa: E402
from orchestrator.uri import (  # noqa: E402
    SQLITE_PREFIX,
    absolute,
    artifact_root,
    check_tracking_uri,
    is_remote,
    sqlite_path,
    tracking_uri,
)
from orchestrator.util import fsync_folder, pid_alive  # noqa: E402

log = logging.getLogger(__name__)

PARENT_TAG = T.PARENT
ERROR_TAG = T.ERROR
STOP_REASON_TAG = T.STOP_REASON
STATUSES = ("FINISHED", "FAILED", "KILLED")

# MLflow's limits per log_batch request.
_MAX_METRICS, _MAX_PARAMS, _MAX_TAGS = 1000, 100, 100
_MAX_TAG_VALUE = 8000
_PACKAGES = ("torch", "timm", "numpy", "mlflow", "optuna", "i2ploc")

_clients: dict[str, MlflowClient] = {}

# MLflow metric names may not contain "@"; our keys ("val/recall@1") are stored as "val/recall_at_1"
# and decoded again by every reader here (get_run, metric_history).
_AT, _AT_STORED = "@", "_at_"


def mlflow_key(key: str) -> str:
    """The name a metric key is stored under in MLflow (for search_runs filters and the UI)."""
    return key.replace(_AT, _AT_STORED)


def metric_key(stored: str) -> str:
    """Inverse of mlflow_key."""
    return stored.replace(_AT_STORED, _AT)


def store_missing(uri: str | None = None) -> bool:
    """A local SQLite store whose database file does not exist yet (opening it would create it)."""
    db = sqlite_path(uri or tracking_uri())
    return db is not None and not db.exists()


def client(uri: str | None = None) -> MlflowClient:
    """One client per store (the SQLite schema check on first use takes a second or two).

    Before the first use of a store: its URI must be one MLflow opens, a server must answer within
    seconds (check_reachable), and a local SQLite store is created atomically or found whole
    (ensure_store). Each failure is a UserError naming the store, never MLflow's retries or traceback.
    """
    # A relative SQLite path names another file after a chdir: the cache (and the client) take the
    # absolute one, or a client made in one folder would go on writing the store of another.
    uri = absolute(uri or tracking_uri())
    if uri not in _clients:
        check_tracking_uri(uri)
        if is_remote(uri):
            check_reachable(uri)
        root = artifact_root(uri)
        if root is not None:
            root.parent.mkdir(parents=True, exist_ok=True)
        ensure_store(uri)
        _clients[uri] = MlflowClient(tracking_uri=uri)
    return _clients[uri]


# ---------------------------------------------------------------- the store itself
# MLflow creates a new SQLite store by running every schema migration in place (several seconds
# on a slow disk). A kill -9 in that window used to leave a file that every later command failed
# on. Here the schema is built in a temporary file beside the store and linked into place only
# once complete: the store's name either does not exist or names a whole store.

# A tracking server that does not answer within this is "unreachable" (both probes together: a wrong
# address is one line within ~15 s of the command's start; a busy server on a loaded machine took 5 s).
PROBE_TIMEOUT_S = 10.0
_CREATING = ".creating-"  # temporary stores: .<db name>.creating-<host>-<pid>


def check_reachable(uri: str, *, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """UserError unless an MLflow tracking server answers at `uri` within `timeout_s`.

    MLflow's own client retries a refused connection with backoff for minutes
    (MLFLOW_HTTP_REQUEST_MAX_RETRIES, MLFLOW_HTTP_REQUEST_TIMEOUT); a short probe first tells a
    wrong address at once: its /health, else its REST API (a server behind an auth layer answers
    401 / 403, which counts: MLflow's client sends the credentials). Something else that answers
    HTTP (a proxy's 404) is not a tracking server either.
    """
    base = uri.rstrip("/")
    deadline = time.monotonic() + timeout_s
    code = _http_status(f"{base}/health", uri=uri, timeout_s=timeout_s)
    if code == 200 or code in (401, 403):
        return
    api = f"{base}/api/2.0/mlflow/experiments/search?max_results=1"
    code = _http_status(api, uri=uri, timeout_s=max(1.0, deadline - time.monotonic()))
    if code != 200 and code not in (401, 403):
        raise UserError(f"tracking server {uri} (MLFLOW_TRACKING_URI) answers, but not as an MLflow tracking "
                        f"server (HTTP {code} on {api}): check the address")


def _http_status(url: str, *, uri: str, timeout_s: float) -> int:
    """The HTTP status `url` answers with; UserError when nothing answers within `timeout_s`."""
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:  # noqa: S310 (http(s) only: is_remote)
            return int(r.status)
    except urllib.error.HTTPError as err:
        return int(err.code)
    except (urllib.error.URLError, OSError, ValueError) as err:
        reason = getattr(err, "reason", err)
        text = getattr(reason, "strerror", None) or str(reason) or type(reason).__name__
        raise UserError(f"tracking server {uri} (MLFLOW_TRACKING_URI) does not answer within {timeout_s:.0f} s "
                        f"({text}): start it, or unset MLFLOW_TRACKING_URI to use the local store") from None


def ensure_store(uri: str) -> None:
    """A local SQLite store is created whole (see above) when missing, else checked for a broken schema."""
    db = sqlite_path(uri)
    if db is None:
        return
    _remove_stale_stores(db)
    if db.exists() and _tables(db):
        check_store(db)
        return
    _create_store(db, replace=db.exists())  # missing, or an empty file (a kill before the first table)


def check_store(db: Path) -> None:
    """UserError (one line, with the way out) for a SQLite store whose schema is not whole: half-created
    by a process killed during MLflow's migrations (by MLflow itself or an older i2ploc), or older."""
    tables = _tables(db)
    version = _schema_version(db) if "alembic_version" in tables else None
    partial = any(t.startswith("_alembic_tmp_") for t in tables)
    head = schema_head()
    if version == head and not partial:
        return
    runs = _count_runs(db) if "runs" in tables else 0
    found = f"schema version {version or 'none'}, MLflow {metadata.version('mlflow')} needs {head}"
    if runs == 0:
        raise UserError(f"tracking store {db} is half-created ({found}; a process was killed while MLflow "
                        f"created it) and holds no runs: delete it (rm {db}) and run the command again")
    raise UserError(f"tracking store {db} has an incomplete or older schema ({found}; {runs} runs): back it up, "
                    f"then run `mlflow db upgrade {SQLITE_PREFIX}{db.resolve()}`")


@functools.cache
def schema_head() -> str:
    """The newest schema revision of the installed MLflow, read from its migration scripts (alembic's own
    lookup costs half a second per command)."""
    import mlflow.store.db_migrations as migrations

    revisions: set[str] = set()
    parents: set[str] = set()
    for script in (Path(migrations.__file__).parent / "versions").glob("*.py"):
        text = script.read_text(encoding="utf-8")
        rev = re.search(r"^revision\s*=\s*['\"]([0-9a-f]+)['\"]", text, re.M)
        down = re.search(r"^down_revision\s*=\s*(.+)$", text, re.M)
        if rev:
            revisions.add(rev.group(1))
        if down:
            parents.update(re.findall(r"['\"]([0-9a-f]+)['\"]", down.group(1)))
    heads = revisions - parents
    if len(heads) == 1:
        return heads.pop()
    from mlflow.store.db.utils import _get_latest_schema_revision  # the scripts' layout changed: ask alembic

    return _get_latest_schema_revision()


def _sqlite(db: Path) -> Any:
    import sqlite3

    # Read only: checking a store never writes it (nor creates a missing one).
    return sqlite3.connect(f"{Path(db).resolve().as_uri()}?mode=ro", uri=True, timeout=30)


def _tables(db: Path) -> set[str]:
    import sqlite3

    try:
        con = _sqlite(db)
        try:
            return {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        finally:
            con.close()
    except sqlite3.DatabaseError as err:
        raise UserError(f"tracking store {db}: not a readable SQLite database ({err}); move it aside to start "
                        "a fresh store") from None


def _schema_version(db: Path) -> str | None:
    con = _sqlite(db)
    try:
        row = con.execute("SELECT version_num FROM alembic_version").fetchone()
    finally:
        con.close()
    return row[0] if row else None


def _count_runs(db: Path) -> int:
    con = _sqlite(db)
    try:
        return int(con.execute("SELECT COUNT(*) FROM runs").fetchone()[0])
    finally:
        con.close()


def _create_store(db: Path, *, replace: bool = False) -> None:
    """MLflow's schema built in `.<name>.creating-<pid>` beside `db`, then linked to `db` (never over a store
    another process finished first; `replace`: over an empty file)."""
    import sqlalchemy
    from mlflow.store.db.utils import _initialize_tables

    db.parent.mkdir(parents=True, exist_ok=True)
    tmp = db.with_name(f".{db.name}{_CREATING}{_host()}-{os.getpid()}")
    _remove_temp(tmp)
    log.info("creating the tracking store %s (MLflow's schema, once)", db)
    engine = sqlalchemy.create_engine(f"{SQLITE_PREFIX}{tmp}")
    try:
        _initialize_tables(engine)  # MLflow's own creation: the initial tables, then every migration
    finally:
        engine.dispose()
    try:
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        if replace:
            os.replace(tmp, db)
        else:
            try:
                os.link(tmp, db)  # fails when another process linked its store first: keep that one
            except FileExistsError:
                pass
            except OSError:  # a file system without hard links
                if not db.exists():
                    os.replace(tmp, db)
        fsync_folder(db.parent)
    finally:
        _remove_temp(tmp)


def _remove_temp(tmp: Path) -> None:
    for path in (tmp, tmp.with_name(tmp.name + "-journal")):
        path.unlink(missing_ok=True)


def _remove_stale_stores(db: Path) -> None:
    """Temporary stores of killed processes of this host (their pid gone) are removed: they were never the
    store. Another host's (a shared folder) are left alone: its pids mean nothing here."""
    if not db.parent.is_dir():
        return
    for tmp in db.parent.glob(f".{db.name}{_CREATING}{_host()}-*"):
        pid = tmp.name.rpartition("-")[2] if not tmp.name.endswith("-journal") else \
            tmp.name.removesuffix("-journal").rpartition("-")[2]
        if pid.isdigit() and not pid_alive(int(pid)):
            tmp.unlink(missing_ok=True)


def _host() -> str:
    return "".join(c if c.isalnum() else "_" for c in platform.node()) or "host"


def _artifact_location(uri: str, experiment: str) -> str | None:
    """Artifacts beside a local SQLite store (`<db dir>/artifacts/<experiment>`); a server decides itself."""
    root = artifact_root(uri)
    if root is None:
        return None
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in experiment)
    return (root.resolve() / safe).as_uri()


def experiment_id(name: str, *, uri: str | None = None, description: str | None = None) -> str:
    """The experiment's id, created on first use (safe when two workers race to create it).

    Created as a model-training experiment with `description` as its note (see experiment_tags);
    an existing one gets the kind tag when it lacks it and the note when `description` is given.
    Refuses (UserError) to write into an experiment whose artifacts live outside a local store's
    folder: see check_artifact_home.
    """
    uri = uri or tracking_uri()
    c = client(uri)
    exp = c.get_experiment_by_name(name)
    if exp is not None:
        check_artifact_home(uri, what=f"experiment {name!r}", location=exp.artifact_location)
        _update_experiment_tags(c, exp, description)
        return exp.experiment_id
    try:
        return c.create_experiment(name, artifact_location=_artifact_location(uri, name),
                                   tags=experiment_tags(description))
    except MlflowException:
        exp = c.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def experiment_name(experiment_id: str, *, uri: str | None = None) -> str:
    return client(uri).get_experiment(experiment_id).name


class RunTracker(Protocol):
    run_id: str

    def log_params(self, params: Mapping[str, Any]) -> None: ...
    def set_tags(self, tags: Mapping[str, Any]) -> None: ...
    def log_metrics(self, metrics: Mapping[str, float], *, step: int) -> None: ...
    def flush(self) -> None: ...
    def log_artifact(self, path: Path, *, artifact_path: str | None = None) -> None: ...
    def log_text(self, text: str, *, artifact_file: str) -> None: ...
    def log_figure(self, figure: Any, *, artifact_file: str) -> None: ...
    def terminate(self, *, status: str, error: str | None = None) -> None: ...


class Tracker:
    """One MLflow run. Metrics are buffered until `flush` (or until the buffer is full)."""

    def __init__(self, *, run_id: str, uri: str | None = None, flush_seconds: float = 30.0,
                 system_metrics: bool = False, resumed: bool = False) -> None:
        self.run_id = run_id
        self.uri = uri or tracking_uri()
        self._client = client(self.uri)
        self._buffer: list[Metric] = []
        self._flush_seconds = flush_seconds
        self._last_flush = time.monotonic()
        self.batches_written = 0  # observable by tests and the overhead benchmark
        self._monitor = _start_system_metrics(run_id, uri=self.uri, resumed=resumed) if system_metrics else None

    def log_params(self, params: Mapping[str, Any]) -> None:
        items = [Param(str(k), _clip(str(v), 6000)) for k, v in params.items()]
        for i in range(0, len(items), _MAX_PARAMS):
            self._client.log_batch(self.run_id, params=items[i:i + _MAX_PARAMS], synchronous=True)

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        items = [RunTag(str(k), _clip(str(v), _MAX_TAG_VALUE)) for k, v in tags.items()]
        for i in range(0, len(items), _MAX_TAGS):
            self._client.log_batch(self.run_id, tags=items[i:i + _MAX_TAGS], synchronous=True)

    def log_metrics(self, metrics: Mapping[str, float], *, step: int) -> None:
        now = int(time.time() * 1000)
        self._buffer.extend(Metric(mlflow_key(k), float(v), now, int(step)) for k, v in metrics.items())
        if len(self._buffer) >= _MAX_METRICS or time.monotonic() - self._last_flush > self._flush_seconds:
            self.flush()

    def flush(self) -> None:
        while self._buffer:
            chunk, self._buffer = self._buffer[:_MAX_METRICS], self._buffer[_MAX_METRICS:]
            self._client.log_batch(self.run_id, metrics=chunk, synchronous=True)
            self.batches_written += 1
        self._last_flush = time.monotonic()

    def log_artifact(self, path: Path, *, artifact_path: str | None = None) -> None:
        self._client.log_artifact(self.run_id, str(path), artifact_path=artifact_path)

    def log_text(self, text: str, *, artifact_file: str) -> None:
        self._client.log_text(self.run_id, text, artifact_file)

    def log_figure(self, figure: Any, *, artifact_file: str) -> None:
        self._client.log_figure(self.run_id, figure, artifact_file)

    def terminate(self, *, status: str, error: str | None = None) -> None:
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status=}")
        if self._monitor is not None:  # its last samples belong to the run: stop it before the status changes
            self._monitor.finish()
            self._monitor = None
        try:
            self.flush()
        finally:
            if error:
                self._client.set_tag(self.run_id, ERROR_TAG, _clip(error, _MAX_TAG_VALUE))
            self._client.set_terminated(self.run_id, status=status)


class NullTracker:
    """Tracking off (the overhead benchmark, dry runs): same interface, writes nothing."""

    def __init__(self, run_id: str = "untracked") -> None:
        self.run_id = run_id
        self.batches_written = 0

    def log_params(self, params: Mapping[str, Any]) -> None: ...
    def set_tags(self, tags: Mapping[str, Any]) -> None: ...
    def log_metrics(self, metrics: Mapping[str, float], *, step: int) -> None: ...
    def flush(self) -> None: ...
    def log_artifact(self, path: Path, *, artifact_path: str | None = None) -> None: ...
    def log_text(self, text: str, *, artifact_file: str) -> None: ...
    def log_figure(self, figure: Any, *, artifact_file: str) -> None: ...
    def terminate(self, *, status: str, error: str | None = None) -> None: ...


def start_run(
    *,
    experiment: str,
    run_name: str,
    tags: Mapping[str, str] | None = None,
    parent_run_id: str | None = None,
    uri: str | None = None,
    description: str | None = None,
    system_metrics: bool | None = None,
) -> Tracker:
    """Create a run (a child of `parent_run_id` when given) and return its tracker.

    The run carries what MLflow's fluent `start_run` would set (user, source, git commit: see
    run_context_tags) under `tags`. `description` goes to the experiment (experiment_id).
    `system_metrics`: MLflow's CPU / RAM / disk / GPU monitor logs `system/*` while the run is
    open; None follows MLflow's own switch MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING.
    """
    uri = uri or tracking_uri()
    exp_id = experiment_id(experiment, uri=uri, description=description)
    all_tags = {**run_context_tags(), **{k: str(v) for k, v in (tags or {}).items()}}
    if parent_run_id:
        all_tags[PARENT_TAG] = parent_run_id
    run = client(uri).create_run(exp_id, tags=all_tags, run_name=run_name)
    return Tracker(run_id=run.info.run_id, uri=uri, system_metrics=system_metrics_enabled(system_metrics))


def reopen_run(*, run_id: str, uri: str | None = None, system_metrics: bool | None = None) -> Tracker:
    """Continue an existing run (resume after a crash or Ctrl-C): status back to RUNNING."""
    uri = uri or tracking_uri()
    c = client(uri)
    run = c.get_run(run_id)  # raises when the run does not exist
    check_artifact_home(uri, what=f"run {run_id}", location=run.info.artifact_uri)
    c.update_run(run_id, status="RUNNING")
    if ERROR_TAG in run.data.tags:  # the error of the interrupted attempt no longer describes the run
        c.delete_tag(run_id, ERROR_TAG)
    return Tracker(run_id=run_id, uri=uri, system_metrics=system_metrics_enabled(system_metrics), resumed=True)


def close_ghost(run_id: str, *, reason: str, uri: str | None = None) -> None:
    """End a run whose process is gone (left RUNNING by kill -9): KILLED, with the reason as its error."""
    c = client(uri)
    c.set_tag(run_id, ERROR_TAG, _clip(reason, _MAX_TAG_VALUE))
    c.set_terminated(run_id, status="KILLED")


def close_orphan(run_id: str, *, reason: str, uri: str | None = None) -> None:
    """A dead attempt that another run of the same config replaced: FAILED with the reason, then
    deleted (MLflow's soft delete: hidden from searches and the UI, restorable with `mlflow runs restore`)."""
    c = client(uri)
    c.set_tag(run_id, ERROR_TAG, _clip(reason, _MAX_TAG_VALUE))
    c.set_terminated(run_id, status="FAILED")
    c.delete_run(run_id)


@dataclass(frozen=True)
class RunInfo:
    run_id: str
    experiment_id: str
    status: str
    run_name: str
    tags: dict[str, str]
    params: dict[str, str]
    metrics: dict[str, float]  # latest value per key
    artifact_uri: str


def get_run(run_id: str, *, uri: str | None = None) -> RunInfo | None:
    """The run's summary, or None when the store has no such run (a local store that does not exist
    yet has none, and reading it must not create it: `train --resume ID`, `eval --run-id ID`)."""
    if store_missing(uri):
        return None
    try:
        run = client(uri).get_run(run_id)
    except MlflowException:
        return None
    return RunInfo(run_id=run.info.run_id, experiment_id=run.info.experiment_id, status=run.info.status,
                   run_name=run.info.run_name, tags=dict(run.data.tags), params=dict(run.data.params),
                   metrics={metric_key(k): v for k, v in run.data.metrics.items()}, artifact_uri=run.info.artifact_uri)


def metric_history(run_id: str, key: str, *, uri: str | None = None) -> list[tuple[int, float]]:
    """[(step, value), ...] in step order."""
    hist = client(uri).get_metric_history(run_id, mlflow_key(key))
    return sorted((m.step, m.value) for m in hist)


def download_artifact(run_id: str, path: str, *, dst: Path, uri: str | None = None) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    return Path(client(uri).download_artifacts(run_id, path, dst_path=str(dst)))


def list_artifacts(run_id: str, path: str | None = None, *, uri: str | None = None) -> list[str]:
    return [f.path for f in client(uri).list_artifacts(run_id, path)]


# ---------------------------------------------------------------- provenance


def git_state(repo: Path) -> tuple[str | None, bool, str]:
    """(commit or None outside a git checkout, tree dirty?, `git diff HEAD` text)."""
    def git(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=30)

    try:
        head = git("rev-parse", "HEAD")
    except (OSError, subprocess.TimeoutExpired):
        return None, False, ""
    if head.returncode != 0:
        return None, False, ""
    status = git("status", "--porcelain", "--untracked-files=no")
    diff = git("diff", "HEAD")
    return head.stdout.strip(), bool(status.stdout.strip()), diff.stdout


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def log_provenance(
    tracker: RunTracker,
    *,
    params: Mapping[str, str],
    config_yaml: str,
    config_hash: str,
    device: str,
    repo: Path | None = None,
) -> None:
    """Params (flattened config), config YAML + hash, git commit / dirty (+ diff), versions, device."""
    repo = repo or Path(__file__).resolve().parents[1]
    commit, dirty, diff = git_state(repo)
    tracker.log_params(params)
    tags: dict[str, str] = {T.CONFIG_HASH: config_hash, T.DEVICE: device,
                            T.GIT_DIRTY: str(dirty).lower(), T.HOST: platform.node()}
    if commit:
        tags[T.GIT_SOURCE_COMMIT] = commit
        tags[T.GIT_COMMIT] = commit
    tags.update({f"{T.VERSION_PREFIX}{k}": v for k, v in package_versions().items()})
    tracker.set_tags(tags)
    tracker.log_text(config_yaml, artifact_file="config.yaml")
    if dirty and diff:
        tracker.log_text(diff, artifact_file="git_diff.patch")


def log_file_text(tracker: RunTracker, *, text: str, name: str) -> None:
    """Write text to a temp file and upload it under `name` (for CSVs that are big for log_text)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_text(text)
        tracker.log_artifact(path)


def _clip(value: str, limit: int) -> str:
    return value if len(value) <= limit else value[: limit - 20] + "...[truncated]"


# ---------------------------------------------------------------- study queries
# (added for orchestrator.study / queue / report: finding a study's runs by tag)


@dataclass(frozen=True)
class RunSummary:
    run_id: str
    status: str
    run_name: str
    tags: dict[str, str]
    params: dict[str, str]
    metrics: dict[str, float]  # latest value per key
    start_s: float | None  # epoch seconds
    end_s: float | None
    # The content digest of the dataset the run trained on (its "train" MLflow dataset input, else
    # its first one); None for a run that logged none.
    data_digest: str | None = None

    @property
    def active_seconds(self) -> float | None:
        """A finished run's working time: the active-time metric (summed over its attempts, no downtime
        between a kill and the resume), else its wall time from start to end; None unless FINISHED."""
        if self.status != "FINISHED":
            return None
        if T.RUN_ACTIVE in self.metrics:
            return float(self.metrics[T.RUN_ACTIVE])
        return self.end_s - self.start_s if self.end_s and self.start_s else None


def find_runs(
    *, experiment: str, tags: Mapping[str, str] | None = None, uri: str | None = None
) -> list[RunSummary]:
    """Every run of the experiment whose tags equal `tags` (oldest first); [] when the experiment is absent.

    Reading never creates the experiment, nor a local store that does not exist yet, so `study plan`
    and `report` in a fresh project write nothing.
    """
    if store_missing(uri):
        return []
    c = client(uri)
    exp = c.get_experiment_by_name(experiment)
    if exp is None:
        return []
    clauses = []
    for key, value in (tags or {}).items():
        clauses.append(f"tags.`{key}` = '{_quote(str(value))}'")
    out: list[RunSummary] = []
    token = None
    while True:
        page = c.search_runs([exp.experiment_id], filter_string=" and ".join(clauses), max_results=1000,
                             order_by=["attributes.start_time ASC"], page_token=token)
        for run in page:
            out.append(RunSummary(
                run_id=run.info.run_id, status=run.info.status, run_name=run.info.run_name,
                tags=dict(run.data.tags), params=dict(run.data.params),
                metrics={metric_key(k): v for k, v in run.data.metrics.items()},
                start_s=run.info.start_time / 1000 if run.info.start_time else None,
                end_s=run.info.end_time / 1000 if run.info.end_time else None,
                data_digest=_train_digest(run),
            ))
        token = page.token
        if not token:
            return out


def _train_digest(run: Any) -> str | None:
    inputs = run.inputs.dataset_inputs if run.inputs else []
    contexts = {t.value: d.dataset.digest for d in inputs for t in d.tags if t.key == MLFLOW_DATASET_CONTEXT}
    return contexts.get("train") or (inputs[0].dataset.digest if inputs else None)


def _quote(value: str) -> str:
    return value.replace("\\", "\\\\").replace("'", "\\'")


# ---------------------------------------------------------------- experiments and run context
# What the MLflow 3 UI reads to present an experiment and its runs. The kind tag says "model
# training" to MLflow's tools (the assistant, UIs that read it); the 3.18 UI itself follows its
# sidebar switch, which our links set (experiment_page below). Runs made with
# MlflowClient.create_run lack the user / source / commit tags that the fluent API adds, which
# leaves "Created by" and "Source" empty: run_context_tags adds them.

EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
TRAINING_EXPERIMENT = "custom_model_development"  # the UI's "model training" experiment kind
NOTE_TAG = "mlflow.note.content"  # the experiment's (or run's) description in the UI
DEFAULT_DESCRIPTION = "Training runs of i2ploc (image -> LiDAR point-cloud localization)."


def experiment_tags(description: str | None) -> dict[str, str]:
    return {EXPERIMENT_KIND_TAG: TRAINING_EXPERIMENT, NOTE_TAG: description or DEFAULT_DESCRIPTION}


def study_description(text: str, *, path: Path) -> str:
    """An experiment's note for a study: its own description, then the file it came from."""
    return f"{text.strip() or 'i2ploc study'}\n\nStudy file: {Path(path).resolve()}"


def _update_experiment_tags(c: MlflowClient, exp: Any, description: str | None) -> None:
    """An experiment made before these tags existed (or by someone else) gets the kind; a study its note."""
    if EXPERIMENT_KIND_TAG not in exp.tags:
        c.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, TRAINING_EXPERIMENT)
    if description and exp.tags.get(NOTE_TAG) != description:
        c.set_experiment_tag(exp.experiment_id, NOTE_TAG, description)


def entry_point(argv: list[str] | None = None) -> str:
    """The command that made the run, e.g. `i2ploc study run` (program name + up to two sub-command words)."""
    argv = sys.argv if argv is None else argv
    if not argv or not argv[0]:
        return "<console>"
    program = Path(argv[0]).name
    if program in ("main.py", "__main__.py"):  # `python -m orchestrator.cli.main`
        program = "i2ploc"
    args = list(argv[1:])
    while args and args[0].startswith("-"):  # global flags (`--system-metrics`, `-v`) take no value
        args.pop(0)
    words = []
    for arg in args[:2]:
        if not re.fullmatch(r"[a-z][a-z0-9-]*", arg):  # an option, a path or a value ends the command
            break
        words.append(arg)
    return " ".join([program, *words])


@functools.cache
def _source_commit() -> str | None:
    """The commit of this checkout of the code (not of the working directory, which may be anything)."""
    commit, _, _ = git_state(Path(__file__).resolve().parents[1])
    return commit


def run_context_tags() -> dict[str, str]:
    """The tags MLflow's fluent `start_run` would set: user, source name / type, git commit.

    MLflow's own context providers (`resolve_tags`, plugins included) give user and source type;
    the source name is the i2ploc command rather than the script path, and the commit is the
    code's, found with git itself (MLflow's lookup needs GitPython and misses a venv entry point).
    """
    from mlflow.tracking.context.registry import resolve_tags
    from mlflow.utils.mlflow_tags import MLFLOW_GIT_COMMIT, MLFLOW_SOURCE_NAME

    tags = {k: str(v) for k, v in resolve_tags().items()}
    tags[MLFLOW_SOURCE_NAME] = entry_point()
    commit = _source_commit()
    if commit:
        tags[MLFLOW_GIT_COMMIT] = commit
    return tags


def system_metrics_enabled(requested: bool | None) -> bool:
    """An explicit request wins; else MLflow's own switch (MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING)."""
    if requested is not None:
        return requested
    from mlflow.environment_variables import MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING

    return bool(MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING.get())


def _start_system_metrics(run_id: str, *, uri: str, resumed: bool) -> Any:
    """MLflow's monitor thread (system/cpu_utilization_percentage, system/system_memory_usage_megabytes,
    system/gpu_* when NVML finds a GPU, ...) every MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL s (10 s)."""
    from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

    monitor = SystemMetricsMonitor(run_id, tracking_uri=uri, resume_logging=resumed)
    monitor.start()
    return monitor


# ---------------------------------------------------------------- artifact home
# MLflow records absolute artifact locations per experiment and run. When the project folder is
# copied or moved, those still name the old folder, and a write through them would land there.
# Writes are refused instead, with the line saying what happened.


def check_artifact_home(uri: str, *, what: str, location: str | None) -> None:
    """UserError when a local SQLite store's experiment / run keeps its artifacts outside the store's folder."""
    root = artifact_root(uri)
    if root is None or not location or not location.startswith("file:"):
        return  # a server or a remote artifact store decides where artifacts go
    home = root.parent.resolve()
    recorded = Path(urllib.parse.unquote(urllib.parse.urlparse(location).path))
    if not recorded.is_relative_to(home):
        raise UserError(
            f"tracking store {home / Path(urllib.parse.urlparse(uri).path).name}: {what} keeps its artifacts in "
            f"{recorded}, outside this store's folder {home} (the folder was copied or moved; MLflow records "
            f"absolute paths): refusing to write into the other folder. Work in the original folder, or start "
            f"a fresh store here (move {home} aside)")


# ---------------------------------------------------------------- dataset lineage


def log_dataset(tracker: RunTracker, *, name: str, path: Path, digest: str, context: str,
                profile: Mapping[str, Any] | None = None) -> None:
    """Record the dataset a run read as an MLflow dataset input (the UI's Dataset column / run page)."""
    if not isinstance(tracker, Tracker):
        return  # tracking off
    from mlflow.data.dataset_source_registry import resolve_dataset_source
    from mlflow.entities import Dataset, DatasetInput, InputTag

    with warnings.catch_warnings():  # a file: URI matches MLflow's local source twice; it says so
        warnings.simplefilter("ignore", UserWarning)
        source = resolve_dataset_source(Path(path).resolve().as_uri())  # the "local" source: {"uri": ...}
    entity = Dataset(name=name, digest=digest, source_type=source._get_source_type(), source=source.to_json(),
                     profile=json.dumps(dict(profile), sort_keys=True) if profile is not None else None)
    inputs = [DatasetInput(dataset=entity, tags=[InputTag(key=MLFLOW_DATASET_CONTEXT, value=context)])]
    for attempt in range(3):
        try:
            tracker._client.log_inputs(tracker.run_id, datasets=inputs)
            return
        except Exception as err:  # MlflowException or SQLAlchemy's IntegrityError, by store
            # Two workers starting their first runs of an experiment at once both insert the dataset
            # row (a SQLite store: "UNIQUE constraint failed: datasets..."); the second attempt finds
            # the row the other one wrote and links this run to it.
            if "UNIQUE constraint" not in str(err) and "IntegrityError" not in str(err) or attempt == 2:
                raise
            time.sleep(0.2 * (attempt + 1))


def run_datasets(run_id: str, *, uri: str | None = None) -> list[dict[str, str]]:
    """[{name, digest, source, context}, ...] of a run's dataset inputs (for tests and reports)."""
    run = client(uri).get_run(run_id)
    out = []
    for item in run.inputs.dataset_inputs if run.inputs else []:
        tags = {t.key: t.value for t in item.tags}
        out.append({"name": item.dataset.name, "digest": item.dataset.digest, "source": item.dataset.source,
                    "context": tags.get(MLFLOW_DATASET_CONTEXT, ""), "profile": item.dataset.profile or ""})
    return out



# ---------------------------------------------------------------- links into the MLflow UI
# MLflow 3.18's UI takes an experiment's view (GenAI or model training) from its sidebar switch,
# remembered in the browser and GenAI by default, not from the experiment's kind tag: a link with
# `workflowType=machine_learning` opens the runs table of the model-training view directly.
ML_VIEW = "workflowType=machine_learning"


def experiment_page(base_url: str, experiment_id: str) -> str:
    return f"{base_url.rstrip('/')}/#/experiments/{experiment_id}/runs?{ML_VIEW}"


def run_page(base_url: str, experiment_id: str, run_id: str) -> str:
    return f"{base_url.rstrip('/')}/#/experiments/{experiment_id}/runs/{run_id}?{ML_VIEW}"


def compare_page(base_url: str, experiment_id: str, run_ids: list[str]) -> str:
    runs = urllib.parse.quote(json.dumps(list(run_ids)))
    return f"{base_url.rstrip('/')}/#/compare-runs?runs={runs}&experiments={urllib.parse.quote(json.dumps([experiment_id]))}&{ML_VIEW}"
