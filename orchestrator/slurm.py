"""Slurm: `i2ploc study submit` (one sbatch job array of `study work` workers) and what a worker
asks of Slurm while it runs (requeue itself before the time limit, the GPUs it was given).

Only the tools every Slurm installation has are used: `sbatch --parsable`, `scontrol`, and in the
printed hints `squeue` and `scancel`. Never `sacct`: many small clusters run without Slurm's
accounting database, where it fails.

The queue in PostgreSQL stays the one source of truth: an array task is a machine, not a run. A
task that starts late, twice, or after the study is done takes nothing twice and exits once the
queue is empty. Each task `exec`s `i2ploc study work`, so that the launcher itself receives the
signals Slurm sends to the batch shell (`--signal=B:USR1@N` before the time limit, SIGTERM from
`scancel` or a requeue): it stops its worker at the next optimiser step, the run's checkpoint goes to
the MLflow artifact store and the run back to the queue. On the warning signal the launcher then
calls `requeue_self()`, so the task comes back and continues (on any node).
"""

from __future__ import annotations

import logging
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from orchestrator.errors import UserError
from orchestrator.slurm_env import allocated_gpus, job_id  # noqa: F401 (allocated_gpus: re-exported)
from orchestrator.uri import absolute, is_remote, is_sqlite

log = logging.getLogger(__name__)

SLURM_DIR = Path("mlruns") / "slurm"  # the scripts written and, by default, the tasks' logs
WARN_SIGNAL = "USR1"  # what the launcher treats as "the time limit is near: checkpoint and requeue"
_TIME_RE = re.compile(r"^(?:(\d+)-)?(\d+)(?::(\d{1,2}))?(?::(\d{1,2}))?$")  # sbatch's --time forms


class SlurmError(UserError):
    """Bad submit options, a storage the array's tasks cannot share, or sbatch missing or refusing."""


class SubmitSpec(BaseModel):
    """What `i2ploc study submit` puts into the sbatch script (everything resolved at submit time)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    study: str  # the name or path as the user gave it (resolved in the project folder)
    study_name: str  # the study's own name (file names, job name)
    storage: str
    tracking_uri: str
    project: Path  # --chdir of every task: study files, data and mlruns/ resolve from here
    i2ploc: tuple[str, ...]  # the command that runs i2ploc on the node (absolute)
    workers: int = Field(default=1, ge=1)  # array tasks
    max_parallel: int | None = Field(default=None, ge=1)
    partition: str | None = None
    gpus_per_worker: int = Field(default=0, ge=0)
    cpus_per_worker: int | None = Field(default=None, ge=1)
    time: str | None = None
    warn_before_s: int = Field(default=120, ge=1)
    sbatch_args: tuple[str, ...] = ()
    set_: tuple[str, ...] = ()
    runs_dir: str | None = None
    checkpoint_every: float | None = Field(default=None, ge=0)
    log_dir: Path

    @field_validator("time")
    @classmethod
    def _time(cls, value: str | None) -> str | None:
        if value is not None and time_limit_s(value) is None:
            raise ValueError(f"--time {value!r}: expected HH:MM:SS, MM:SS, minutes or D-HH:MM:SS")
        return value

    @field_validator("sbatch_args")
    @classmethod
    def _sbatch_args(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for arg in value:  # each becomes one `#SBATCH` line of the script
            if not arg.startswith("-") or any(c in arg for c in "\n\r"):
                raise ValueError(f"--sbatch-arg {arg!r}: expected one sbatch option, e.g. --sbatch-arg=--mem=16G")
        return value

    @model_validator(mode="after")
    def _warning_fits(self) -> SubmitSpec:
        limit = time_limit_s(self.time) if self.time else None
        if limit is not None and limit <= self.warn_before_s:
            raise ValueError(f"--time {self.time}: not longer than the warning signal's {self.warn_before_s} s "
                             "before the limit (--warn-before)")
        return self

    @property
    def job_name(self) -> str:
        return f"i2ploc-{self.study_name}"

    @property
    def log_pattern(self) -> str:
        """One log file per array task (%A: the array's job id, %a: the task index)."""
        return str(self.log_dir / f"{self.study_name}-%A_%a.log")


@dataclass(frozen=True)
class Submitted:
    job_id: str | None  # None for --dry-run
    script: str
    script_path: Path | None  # None for --dry-run


# ----------------------------------------------------------------------------- checks
def check_storage(url: str | None) -> str:
    """The queue URL the array's tasks share: PostgreSQL only (tasks on several nodes cannot share
    a journal file or SQLite). One-line SlurmError otherwise."""
    if url is None or not url.strip():
        raise SlurmError("study submit needs --storage postgresql://user@host/db: the array's tasks share "
                         "the queue there (a journal file is local to one machine)")
    url = url.strip()
    scheme = urlsplit(url).scheme.lower()
    if is_sqlite(url):
        raise SlurmError(f"--storage {redact(url)}: SQLite cannot be shared by the tasks of a job array; "
                         "use postgresql://user@host/db")
    if scheme in ("", "journal", "file") or url.endswith(".journal"):
        raise SlurmError(f"--storage {redact(url)}: a journal file is local to one machine; the tasks of a job "
                         "array need postgresql://user@host/db")
    if not (scheme in ("postgresql", "postgres") or scheme.startswith("postgresql+")):
        raise SlurmError(f"--storage {redact(url)}: unsupported scheme {scheme!r}; use postgresql://user@host/db")
    parts = urlsplit(url)
    if not parts.hostname or not parts.path.strip("/"):
        raise SlurmError(f"--storage {redact(url)}: expected postgresql://user[:password]@host[:port]/database")
    return url


def warn_reach(spec: SubmitSpec) -> None:
    """What only a single-node cluster (or a shared filesystem) can use: warned about, not refused
    (a one-node cluster is a real set-up). A local tracking store (SQLite, a file folder); a queue
    on a loopback address."""
    if not is_remote(spec.tracking_uri):
        log.warning("MLFLOW_TRACKING_URI is a local store (%s): tasks on other nodes reach it only through a "
                    "shared filesystem; for a cluster start `mlflow server` and export "
                    "MLFLOW_TRACKING_URI=http://HOST:PORT", spec.tracking_uri)
    if urlsplit(spec.storage).hostname in ("localhost", "127.0.0.1", "::1"):
        log.warning("--storage %s names this machine by a loopback address: tasks on other nodes cannot reach "
                    "it (fine on a single-node cluster)", redact(spec.storage))


def time_limit_s(text: str) -> int | None:
    """Seconds of an sbatch --time value (minutes, MM:SS, HH:MM:SS, D-HH[:MM[:SS]]); None if malformed."""
    m = _TIME_RE.match(text.strip())
    if not m:
        return None
    days, a, b, c = m.groups()
    if days is not None:  # D-HH, D-HH:MM, D-HH:MM:SS
        return int(days) * 86400 + int(a) * 3600 + int(b or 0) * 60 + int(c or 0)
    if b is None:  # minutes
        return int(a) * 60
    if c is None:  # MM:SS
        return int(a) * 60 + int(b)
    return int(a) * 3600 + int(b) * 60 + int(c)


def i2ploc_command() -> tuple[str, ...]:
    """This installation's i2ploc by absolute path (the venv's entry point beside the interpreter,
    not resolved through symlinks: that would leave the venv), else `python -m` of the CLI."""
    beside = Path(sys.executable).absolute().parent / "i2ploc"
    if beside.is_file() and os.access(beside, os.X_OK):
        return (str(beside),)
    return (str(Path(sys.executable).absolute()), "-m", "orchestrator.cli.main")


def redact(url: str) -> str:
    parts = urlsplit(url)
    return url.replace(f":{parts.password}@", ":***@") if parts.password else url


def make_spec(*, study: str, study_name: str, storage: str | None, workers: int = 1,
              max_parallel: int | None = None, partition: str | None = None, gpus_per_worker: int = 0,
              cpus_per_worker: int | None = None, time_limit: str | None = None, warn_before_s: int = 120,
              sbatch_args: list[str] | None = None, set_: list[str] | None = None, runs_dir: str | None = None,
              checkpoint_every: float | None = None, tracking_uri: str, project: Path | None = None,
              log_dir: Path | None = None) -> SubmitSpec:
    """The submission, checked: the storage the tasks share, the tracking store they reach, the
    options (one-line SlurmError for the first bad one)."""
    url = check_storage(storage)
    project = (project or Path.cwd()).absolute()
    try:
        spec = SubmitSpec(
            study=study, study_name=study_name, storage=url, tracking_uri=absolute(tracking_uri),
            project=project, i2ploc=i2ploc_command(), workers=workers, max_parallel=max_parallel,
            partition=partition, gpus_per_worker=gpus_per_worker, cpus_per_worker=cpus_per_worker,
            time=time_limit, warn_before_s=warn_before_s, sbatch_args=tuple(sbatch_args or ()),
            set_=tuple(set_ or ()), runs_dir=runs_dir, checkpoint_every=checkpoint_every,
            log_dir=(project / (log_dir or SLURM_DIR)) if not (log_dir and log_dir.is_absolute()) else log_dir)
    except ValidationError as err:
        first = err.errors()[0]
        msg = str(first.get("msg", err)).removeprefix("Value error, ")
        where = ".".join(str(x) for x in first.get("loc", ()))
        raise SlurmError(msg if msg.startswith("--") else f"{where}: {msg}") from None
    return spec


# ----------------------------------------------------------------------------- the script
def _node_expanded(text: str) -> str:
    """`text` in double quotes for bash: $VAR / ${VAR} expand on the node when the task starts
    (so a run folder can name $SLURM_ARRAY_TASK_ID or $TMPDIR); quotes, backslashes and backticks
    stay literal."""
    return '"' + re.sub(r'([\\"`])', r"\\\1", text) + '"'


def render_script(spec: SubmitSpec) -> str:
    """The sbatch script (pure): directives, environment, one `exec i2ploc study work` per task."""
    array = f"0-{spec.workers - 1}" + (f"%{spec.max_parallel}" if spec.max_parallel else "")
    directives = [
        ("--job-name", spec.job_name, "shown by squeue"),
        ("--array", array, f"{spec.workers} worker(s)" + (f", at most {spec.max_parallel} at once"
                                                           if spec.max_parallel else "")),
        ("--chdir", str(spec.project), "the project folder: study files, data, mlruns/"),
        ("--output", spec.log_pattern, "one log per task (%A job, %a task)"),
        ("--open-mode", "append", "a requeued task continues its log instead of overwriting it"),
        ("--requeue", None, "a preempted or failed node's task comes back"),
        ("--signal", f"B:{WARN_SIGNAL}@{spec.warn_before_s}",
         f"{spec.warn_before_s} s before the time limit: checkpoint, requeue"),
        ("--ntasks", "1", "one launcher per array task"),
    ]
    if spec.partition:
        directives.append(("--partition", spec.partition, None))
    if spec.cpus_per_worker:
        directives.append(("--cpus-per-task", str(spec.cpus_per_worker), None))
    if spec.gpus_per_worker:
        directives.append(("--gres", f"gpu:{spec.gpus_per_worker}", "the task's GPUs (a run trains on one)"))
    if spec.time:
        directives.append(("--time", spec.time, None))
    lines = [
        "#!/bin/bash",
        f"# i2ploc study submit {spec.study_name}: written {time.strftime('%Y-%m-%d %H:%M:%S')}.",
        "# Each array task is one worker of the study's shared queue (PostgreSQL): it takes runs until",
        "# none is left. A task that starts late or twice takes nothing twice.",
    ]
    for key, value, why in directives:
        line = f"#SBATCH {key}" + (f"={value}" if value is not None else "")
        lines.append(line if not why else f"{line:<56} # {why}")
    for arg in spec.sbatch_args:  # after ours: sbatch keeps the last value given for an option
        lines.append(f"{'#SBATCH ' + arg:<56} # --sbatch-arg")
    work = [*spec.i2ploc, "study", "work", spec.study, "--storage", spec.storage, "--workers", "1"]
    for item in spec.set_:
        work += ["--set", item]
    if spec.checkpoint_every is not None:
        work += ["--checkpoint-every", f"{spec.checkpoint_every:g}"]
    cmd = shlex.join(work)
    if spec.runs_dir is not None:
        cmd += " --runs-dir " + _node_expanded(spec.runs_dir)
    lines += [
        "",
        "set -euo pipefail",
        "",
        "# Runs, metrics and checkpoints go to this tracking store; without a shared filesystem it",
        "# must be a server (http://...) that every node reaches: a resumed run's checkpoint comes",
        "# from its artifact store.",
        f"export MLFLOW_TRACKING_URI={shlex.quote(spec.tracking_uri)}",
        "export PYTHONUNBUFFERED=1  # log lines reach the task's log as they are written",
        "# The log is a file: no progress bars or per-run links from MLflow in it.",
        "export MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR=false MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT=true",
        "",
        'echo "[i2ploc] $(date -u +%Y-%m-%dT%H:%M:%SZ) task ${SLURM_ARRAY_TASK_ID} of job ${SLURM_ARRAY_JOB_ID}'
        ' (restart ${SLURM_RESTART_COUNT:-0}) on $(hostname)"',
        "",
        "# exec: the launcher replaces this shell, so the signals Slurm sends to the batch shell",
        "# (the time-limit warning, scancel, a requeue) reach it and it can checkpoint its run.",
        f"exec {cmd}",
        "",
    ]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- submitting
def write_script(spec: SubmitSpec, *, text: str) -> Path:
    """The script under the log folder (`NAME-YYYYmmdd-HHMMSS.sbatch`), written whole or not at all;
    private (0600) when the storage URL carries a password."""
    spec.log_dir.mkdir(parents=True, exist_ok=True)
    path = spec.log_dir / f"{spec.study_name}-{time.strftime('%Y%m%d-%H%M%S')}.sbatch"
    tmp = path.with_suffix(".sbatch.tmp")
    tmp.write_text(text)
    tmp.chmod(0o600 if urlsplit(spec.storage).password else 0o644)
    tmp.replace(path)
    return path


def submit(spec: SubmitSpec, *, dry_run: bool = False) -> Submitted:
    """Write the script and hand it to `sbatch --parsable` (dry_run: only render it); SlurmError
    when sbatch is missing or refuses it (its own first line)."""
    text = render_script(spec)
    if dry_run:  # a dry run writes nothing (and connects to nothing)
        warn_reach(spec)
        return Submitted(job_id=None, script=text, script_path=None)
    prepare_storage(spec)
    sbatch = shutil.which("sbatch")
    if sbatch is None:
        raise SlurmError("sbatch not found: run study submit on a Slurm login node (or --dry-run to see the script)")
    warn_reach(spec)  # only for a submission that is otherwise fine
    path = write_script(spec, text=text)
    try:
        proc = subprocess.run([sbatch, "--parsable", str(path)], capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        raise SlurmError(f"sbatch did not answer within 120 s (script kept at {path})") from None
    if proc.returncode != 0:
        first = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[0]
        raise SlurmError(f"sbatch refused {path}: {first}")
    job_id = proc.stdout.strip().split(";")[0]  # "ID" or "ID;cluster"
    if not job_id.isdigit():
        raise SlurmError(f"sbatch printed no job id ({proc.stdout.strip()!r}); script at {path}")
    return Submitted(job_id=job_id, script=text, script_path=path)


def prepare_storage(spec: SubmitSpec) -> None:
    """Open the queue storage once before any task starts: a URL the login node cannot reach fails
    here on one line (StorageError), not in every task's log; and the queue's schema and tables
    exist before the tasks start together (PostgreSQL lets concurrent CREATE TABLE IF NOT EXISTS
    of one fresh database fail with a duplicate-key error)."""
    from orchestrator.storage import open_storage  # optuna, sqlalchemy: only for a real submission

    open_storage(spec.storage, study=spec.study_name)


def follow_hints(spec: SubmitSpec, job_id: str) -> list[str]:
    """How to watch, check and cancel what was submitted (printed by `study submit`)."""
    logs = spec.log_pattern.replace("%A", job_id).replace("%a", "*")
    plan = shlex.join(["i2ploc", "study", "plan", spec.study, "--storage", redact(spec.storage),
                       *(a for x in spec.set_ for a in ("--set", x))])
    return [f"  tasks:   squeue -j {job_id}",
            f"  logs:    tail -f {logs}",
            f"  runs:    {plan}",
            f"  cancel:  scancel {job_id}   (each task checkpoints its run and puts it back in the queue)"]


# ----------------------------------------------------------------------------- inside a task
def requeue_self(env: Mapping[str, str] | None = None, *, timeout_s: float = 30) -> bool:
    """Put this Slurm task back in the queue (`scontrol requeue`), e.g. on the time-limit warning,
    after its run was checkpointed. True when Slurm accepted it; never raises; logs one line."""
    jid = job_id(env)
    if jid is None:
        log.info("not a Slurm job: nothing to requeue")
        return False
    try:
        proc = subprocess.run(["scontrol", "requeue", jid], capture_output=True, text=True, timeout=timeout_s)
    except Exception as err:  # scontrol missing, a hung controller...: called while stopping, nothing may escape
        log.warning("could not requeue Slurm job %s: %s", jid, err)
        return False
    if proc.returncode != 0:
        first = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[0]
        log.warning("scontrol requeue %s failed: %s", jid, first)
        return False
    log.warning("requeued Slurm job %s: it starts again and resumes the study's queue", jid)
    return True


