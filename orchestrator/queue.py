"""Work distribution: a study's runs as enqueued trials of an Optuna study, pulled by workers.

The queue is an Optuna study (`study:<name>`) in a storage (orchestrator.storage) holding one
WAITING trial per run to do, with user attrs {config_hash, row, seed, config}. A worker pops a
waiting trial by switching it WAITING -> RUNNING, which the storage grants to exactly one
process (the same atomic step `Study.ask` uses to pop; we call it directly so that an empty
queue never creates stray trials). Why Optuna and not a queue of our own: the same storage
works on one machine (journal file, no server) and across machines (PostgreSQL), and
`optuna-dashboard` shows it.

Guarantees, and how:
- A finished run is never run again: before a run starts, the worker asks MLflow for a FINISHED
  run with the same config hash in the study's experiment.
- No run executes twice at once: a popped trial only runs when it is the lowest-numbered
  WAITING/live-RUNNING trial of its config hash (duplicates can appear when two launches sync
  the queue at the same time); the others are PRUNED as duplicates.
- A dead worker releases its run: every running trial carries a lease (host, pid, heartbeat).
  A trial is stale when its pid is gone (same host: detected at once, e.g. after kill -9) or its
  heartbeat is older than the grace period (other hosts; PostgreSQL also has Optuna's native
  heartbeat). Stale trials are failed and re-enqueued; the next worker resumes the run from
  `run_dir/last.pt` inside the same MLflow run.
"""

from __future__ import annotations

import importlib
import json
import logging
import multiprocessing as mp
import os
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.exceptions import UpdateFinishedTrialError
from optuna.trial import FrozenTrial, TrialState

from orchestrator.config import RunConfig, config_hash
from orchestrator.errors import UserError
from orchestrator.storage import CORE_ATTRS, QueueStorage, fail_stale_native, open_storage
from orchestrator.study import PlannedRun

log = logging.getLogger(__name__)

DEFAULT_RUN_FN = "orchestrator.runner:execute_run"
CHECKPOINTS = Path("mlruns") / "checkpoints"
# user-attr keys of a queue trial
A_HASH, A_ROW, A_SEED, A_CONFIG, A_ATTEMPT = CORE_ATTRS + ("attempt",)
A_HOST, A_PID, A_WORKER, A_BEAT, A_OUTCOME, A_RUN_ID, A_ERROR, A_DURATION = (
    "host", "pid", "worker", "heartbeat", "outcome", "run_id", "error", "duration_s")
# outcomes (user attr `outcome` of a finished queue trial)
FINISHED, FAILED, KILLED, RELEASED, DUPLICATE, ALREADY_DONE, INTERRUPTED = (
    "FINISHED", "FAILED", "KILLED", "released", "duplicate", "already-finished", "interrupted")
TAG_ROW, TAG_SEED, TAG_HASH, TAG_STUDY = "i2ploc.row", "i2ploc.seed", "i2ploc.config_hash", "i2ploc.study"

optuna.logging.set_verbosity(optuna.logging.WARNING)


def queue_name(study: str) -> str:
    return f"study:{study}"


@dataclass(frozen=True)
class Job:
    trial_id: int
    number: int
    config_hash: str
    row: str
    seed: int
    config: RunConfig


class Queue:
    """One study's queue in one storage (one instance per process: storages are not fork-safe)."""

    def __init__(self, qs: QueueStorage, *, study: str, host: str | None = None) -> None:
        self.qs = qs
        self.storage = qs.storage
        self.study_name = study
        self.host = host or platform.node()
        try:
            self.optuna = optuna.create_study(study_name=queue_name(study), storage=self.storage,
                                              load_if_exists=True, direction="maximize")
        except Exception as err:  # an unreachable server surfaces here on first use
            raise UserError(f"queue storage {qs.url}: {str(err).splitlines()[0]}") from None
        self.study_id = self.storage.get_study_id_from_name(queue_name(study))

    # ------------------------------------------------------------------ reading
    def trials(self, states: Sequence[TrialState] | None = None) -> list[FrozenTrial]:
        return self.storage.get_all_trials(self.study_id, deepcopy=False, states=tuple(states) if states else None)

    def is_stale(self, t: FrozenTrial, *, now: float | None = None) -> bool:
        return is_stale(t, host=self.host, grace_s=self.qs.grace_s, now=now)

    def counts(self, *, finished_hashes: Iterable[str] = ()) -> dict[str, int]:
        """done / running / pending / failed, one per config hash (the latest trial of a hash decides)."""
        latest: dict[str, FrozenTrial] = {}
        for t in self.trials():
            h = t.user_attrs.get(A_HASH)
            if h and t.user_attrs.get(A_OUTCOME) not in (DUPLICATE,):
                latest[h] = t
        out = {"done": 0, "running": 0, "pending": 0, "failed": 0}
        done = set(finished_hashes)
        for h, t in latest.items():
            if h in done or t.user_attrs.get(A_OUTCOME) in (FINISHED, ALREADY_DONE):
                out["done"] += 1
            elif t.state == TrialState.RUNNING:
                out["running"] += 1
            elif t.state == TrialState.WAITING or t.user_attrs.get(A_OUTCOME) in (RELEASED, INTERRUPTED):
                out["pending"] += 1
            else:
                out["failed"] += 1
        return out

    # ------------------------------------------------------------------ filling
    def sync(self, runs: Sequence[PlannedRun], *, finished: set[str], retry_failed: bool) -> int:
        """Enqueue every run that is not finished and has no waiting or live trial; returns how many."""
        self.release_stale()
        by_hash: dict[str, list[FrozenTrial]] = {}
        for t in self.trials():
            by_hash.setdefault(t.user_attrs.get(A_HASH, ""), []).append(t)
        added = 0
        for run in runs:
            if run.config_hash in finished:
                continue
            ts = by_hash.get(run.config_hash, [])
            if any(t.state == TrialState.WAITING or (t.state == TrialState.RUNNING and not self.is_stale(t))
                   for t in ts):
                continue
            if not retry_failed and ts and ts[-1].user_attrs.get(A_OUTCOME) in (FAILED, KILLED):
                continue
            self.enqueue(run, attempt=len(ts) + 1)
            added += 1
        return added

    def enqueue(self, run: PlannedRun, *, attempt: int = 1) -> None:
        self.optuna.enqueue_trial(params={}, user_attrs={
            A_HASH: run.config_hash, A_ROW: run.row, A_SEED: run.seed, A_ATTEMPT: attempt,
            A_CONFIG: json.dumps(run.config.model_dump(mode="json"), sort_keys=True),
        })

    def release_stale(self) -> list[int]:
        """Fail the trials of dead workers and put a fresh copy of each back in the queue."""
        fail_stale_native(self.optuna)  # PostgreSQL heartbeat (its callback re-enqueues a copy)
        released = []
        for t in self.trials(states=(TrialState.RUNNING,)):
            if not self.is_stale(t):
                continue
            try:
                self.storage.set_trial_user_attr(t._trial_id, A_OUTCOME, RELEASED)
                if not self.storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL):
                    continue
            except UpdateFinishedTrialError:
                continue  # another process released it (or the worker finished) first
            attrs = t.user_attrs
            log.warning("worker %s of run %s (%s seed %s) is gone: run re-queued",
                        attrs.get(A_WORKER, "?"), attrs.get(A_HASH), attrs.get(A_ROW), attrs.get(A_SEED))
            keep = {k: attrs[k] for k in CORE_ATTRS if k in attrs}
            self.optuna.enqueue_trial(params={}, user_attrs={**keep, A_ATTEMPT: int(attrs.get(A_ATTEMPT, 1)) + 1})
            released.append(t.number)
        return released

    # ------------------------------------------------------------------ working
    def pop(self, *, worker: str) -> Job | None:
        """Take one waiting trial (exactly one process gets each) and lease it to this process."""
        for t in self.trials(states=(TrialState.WAITING,)):
            try:
                if not self.storage.set_trial_state_values(t._trial_id, state=TrialState.RUNNING):
                    continue
            except UpdateFinishedTrialError:
                continue
            now = time.time()
            # pid last: its presence is what makes other processes judge the lease
            for key, value in ((A_BEAT, now), (A_HOST, self.host), (A_WORKER, worker), (A_PID, os.getpid())):
                self.storage.set_trial_user_attr(t._trial_id, key, value)
            attrs = t.user_attrs
            try:
                cfg = RunConfig.model_validate(json.loads(attrs[A_CONFIG]))
            except Exception as err:  # a trial written by an incompatible version of the config schema
                self.finish_trial(t._trial_id, state=TrialState.FAIL, outcome=FAILED,
                                  error=f"config of queued run does not validate here: {str(err).splitlines()[0]}")
                continue
            if config_hash(cfg) != attrs[A_HASH]:
                self.finish_trial(t._trial_id, state=TrialState.FAIL, outcome=FAILED,
                                  error="config hash differs on this worker (different code version?)")
                continue
            return Job(trial_id=t._trial_id, number=t.number, config_hash=attrs[A_HASH], row=attrs[A_ROW],
                       seed=int(attrs[A_SEED]), config=cfg)
        return None

    def is_duplicate(self, job: Job) -> bool:
        """Another waiting or live trial of the same config with a lower number owns this run."""
        for t in self.trials(states=(TrialState.WAITING, TrialState.RUNNING)):
            if t.user_attrs.get(A_HASH) == job.config_hash and t.number < job.number:
                if t.state == TrialState.WAITING or not self.is_stale(t):
                    return True
        return False

    def heartbeat(self, job: Job) -> None:
        self.storage.set_trial_user_attr(job.trial_id, A_BEAT, time.time())
        if self.qs.heartbeat_s is not None:
            self.storage.record_heartbeat(job.trial_id)  # Optuna's own (RDB): fail_stale_trials reads it

    def has_live_running(self) -> bool:
        return any(not self.is_stale(t) for t in self.trials(states=(TrialState.RUNNING,)))

    def finish_trial(self, trial_id: int, *, state: TrialState, outcome: str, value: float | None = None,
                     run_id: str | None = None, error: str | None = None, duration_s: float | None = None) -> bool:
        """Record the outcome on the trial; False when the trial was already finished (released as stale)."""
        try:
            for key, v in ((A_OUTCOME, outcome), (A_RUN_ID, run_id), (A_ERROR, error), (A_DURATION, duration_s)):
                if v is not None:
                    self.storage.set_trial_user_attr(trial_id, key, v[:2000] if isinstance(v, str) else v)
            values = [value if value is not None else 0.0] if state == TrialState.COMPLETE else None
            self.storage.set_trial_state_values(trial_id, state=state, values=values)
            return True
        except UpdateFinishedTrialError:
            return False


def is_stale(t: FrozenTrial, *, host: str, grace_s: float, now: float | None = None) -> bool:
    """A RUNNING trial whose worker is gone (pid dead on this host) or silent past the grace period.

    Shared by the study queue and the tuner: both lease trials with the same user attrs.
    """
    if t.state != TrialState.RUNNING:
        return False
    attrs = t.user_attrs
    now = time.time() if now is None else now
    if A_PID not in attrs:
        # popped but not yet leased (a worker between its pop and its first attr write)
        started = t.datetime_start.timestamp() if t.datetime_start else now
        return now - started > grace_s
    if attrs.get(A_HOST) == host:
        return not pid_alive(int(attrs[A_PID]))
    return now - float(attrs.get(A_BEAT, 0.0)) > grace_s


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, belongs to someone else
    try:  # a killed child that its parent has not reaped yet is a zombie: gone for our purpose
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


# ---------------------------------------------------------------------------- workers
@dataclass(frozen=True)
class WorkerSpec:
    """Everything a worker process needs (picklable: workers start with the spawn method)."""

    index: int
    device: str  # "cpu" or a CUDA device index
    threads: int  # torch intra-op threads
    study: str
    storage_url: str | None
    queue_dir: str | None
    experiment: str
    parent_run_id: str | None
    checkpoints: str
    run_fn: str = DEFAULT_RUN_FN  # "module:function" with execute_run's signature
    tracking_uri: str | None = None
    poll_s: float = 1.0
    grace_s: int | None = None
    heartbeat_s: float = 10.0


@dataclass
class WorkerEvent:
    worker: int
    kind: str  # "start" | "epoch" | "end" | "exit"
    row: str = ""
    seed: int = 0
    config_hash: str = ""
    epoch: int = 0
    epochs: int = 0
    status: str = ""
    duration_s: float = 0.0
    error: str = ""
    time: float = field(default_factory=time.time)


def load_run_fn(spec: str) -> Callable[..., Any]:
    module, _, name = spec.partition(":")
    if not module or not name:
        raise ValueError(f"run function must be 'module:function', got {spec=}")
    return getattr(importlib.import_module(module), name)


def worker_main(spec: WorkerSpec, events: Any = None) -> int:
    """A worker process: pull runs until the queue is empty and nobody else is running. Returns #failed."""
    # Bind the device before torch is imported anywhere in this process.
    os.environ["CUDA_VISIBLE_DEVICES"] = "" if spec.device == "cpu" else spec.device
    os.environ["OMP_NUM_THREADS"] = str(spec.threads)
    os.environ["MKL_NUM_THREADS"] = str(spec.threads)
    if spec.tracking_uri:
        os.environ["MLFLOW_TRACKING_URI"] = spec.tracking_uri
    # Ctrl-C reaches every process of the terminal's group; SIGTERM (from the launcher) acts the same.
    signal.signal(signal.SIGTERM, raise_interrupt)
    signal.signal(signal.SIGINT, raise_interrupt)
    from orchestrator import tracking
    from orchestrator.log import setup_logging

    setup_logging(quiet=True)  # a worker's warnings (released runs, failures) reach the terminal
    run_fn = load_run_fn(spec.run_fn)
    if "torch" in sys.modules:  # the run function uses torch: it read OMP_NUM_THREADS, make sure anyway
        sys.modules["torch"].set_num_threads(spec.threads)
    kwargs: dict[str, Any] = {} if spec.grace_s is None else {"grace_s": spec.grace_s}
    queue = Queue(open_storage(spec.storage_url, study=spec.study,
                               queue_dir=Path(spec.queue_dir) if spec.queue_dir else None, **kwargs), study=spec.study)
    name = f"{queue.host}:{os.getpid()}/w{spec.index}"
    emit = _emitter(events, spec.index)
    failed = 0
    try:
        while True:
            queue.release_stale()
            job = queue.pop(worker=name)
            if job is None:
                if queue.has_live_running():
                    time.sleep(spec.poll_s)  # stay: a worker that dies releases its run to us
                    continue
                if queue.trials(states=(TrialState.WAITING,)):
                    continue
                break
            if queue.is_duplicate(job):
                queue.finish_trial(job.trial_id, state=TrialState.PRUNED, outcome=DUPLICATE)
                continue
            if any(r.status == "FINISHED"
                   for r in tracking.find_runs(experiment=spec.experiment, tags={TAG_HASH: job.config_hash})):
                queue.finish_trial(job.trial_id, state=TrialState.PRUNED, outcome=ALREADY_DONE)
                continue
            if not _run_job(job, spec=spec, queue=queue, run_fn=run_fn, emit=emit):
                failed += 1
    except KeyboardInterrupt:
        log.warning("worker %d interrupted", spec.index)
    finally:
        emit(WorkerEvent(worker=spec.index, kind="exit"))
    return failed


def _run_job(job: Job, *, spec: WorkerSpec, queue: Queue, run_fn: Callable[..., Any],
             emit: Callable[[WorkerEvent], None]) -> bool:
    """Execute one run under a heartbeat; record its outcome on the trial. True when it finished."""
    epochs = job.config.train.epochs
    emit(WorkerEvent(worker=spec.index, kind="start", row=job.row, seed=job.seed, config_hash=job.config_hash,
                     epochs=epochs))
    stop = threading.Event()
    beat = threading.Thread(target=_beat, args=(queue, job, stop, spec.heartbeat_s), daemon=True)
    beat.start()

    def on_epoch(epoch: int, metrics: Mapping[str, float]) -> None:
        emit(WorkerEvent(worker=spec.index, kind="epoch", row=job.row, seed=job.seed,
                         config_hash=job.config_hash, epoch=epoch, epochs=epochs))

    t0 = time.monotonic()
    try:
        outcome = run_fn(
            job.config,
            run_dir=Path(spec.checkpoints) / spec.study / job.config_hash,
            experiment=spec.experiment,
            run_name=f"{job.row} seed={job.seed}",
            tags={TAG_ROW: job.row, TAG_SEED: str(job.seed), TAG_HASH: job.config_hash, TAG_STUDY: spec.study},
            parent_run_id=spec.parent_run_id,
            epoch_callback=on_epoch,
            quiet=True,
        )
    except KeyboardInterrupt:
        queue.finish_trial(job.trial_id, state=TrialState.FAIL, outcome=INTERRUPTED,
                           duration_s=time.monotonic() - t0)
        emit(WorkerEvent(worker=spec.index, kind="end", row=job.row, seed=job.seed, config_hash=job.config_hash,
                         status=INTERRUPTED))
        raise
    except Exception as err:  # a bug in the run function: record it, the study goes on
        log.exception("run %s (%s seed %d) raised", job.config_hash, job.row, job.seed)
        queue.finish_trial(job.trial_id, state=TrialState.FAIL, outcome=FAILED, error=f"{type(err).__name__}: {err}",
                           duration_s=time.monotonic() - t0)
        emit(WorkerEvent(worker=spec.index, kind="end", row=job.row, seed=job.seed, config_hash=job.config_hash,
                         status=FAILED, error=str(err)))
        return False
    finally:
        stop.set()
        beat.join(timeout=5)
    ok = outcome.status == "FINISHED"
    # In a study nothing stops a run on purpose, so KILLED means interrupted: run it again later.
    status = INTERRUPTED if outcome.status == "KILLED" else outcome.status
    value = outcome.metrics.get("test/recall@1") if ok else None
    recorded = queue.finish_trial(
        job.trial_id, state=TrialState.COMPLETE if ok else TrialState.FAIL,
        outcome=status, value=value if value is not None and value == value else 0.0,
        run_id=outcome.run_id, error=outcome.error, duration_s=outcome.duration_s,
    )
    if not recorded:
        log.warning("run %s finished after its lease was released (another worker may have resumed it)",
                    job.config_hash)
    emit(WorkerEvent(worker=spec.index, kind="end", row=job.row, seed=job.seed, config_hash=job.config_hash,
                     status=outcome.status, duration_s=outcome.duration_s, error=outcome.error or ""))
    return ok


def _beat(queue: Queue, job: Job, stop: threading.Event, every: float) -> None:
    while not stop.wait(every):
        try:
            queue.heartbeat(job)
        except UpdateFinishedTrialError:
            return  # released as stale by someone else: nothing left to keep alive
        except Exception:  # a storage hiccup must not kill the run; the next beat retries
            log.debug("heartbeat failed", exc_info=True)


def _emitter(events: Any, index: int) -> Callable[[WorkerEvent], None]:
    def emit(ev: WorkerEvent) -> None:
        if events is not None:
            try:
                events.put_nowait(ev)
            except Exception:  # the launcher is gone or the pipe is full: progress is best effort
                pass
        elif ev.kind == "end":
            log.info("w%d %s seed %d (%s): %s", index, ev.row, ev.seed, ev.config_hash, ev.status)

    return emit


def raise_interrupt(signum: int, frame: Any) -> None:
    # Once: Ctrl-C (SIGINT) and the launcher's SIGTERM both arrive, and a second interrupt must
    # not cut short the first one's clean-up (marking the run KILLED and the trial interrupted).
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise KeyboardInterrupt


# ---------------------------------------------------------------------------- launcher side
def parse_devices(devices: str | None, *, workers: int | None) -> list[str]:
    """`cpu` / `0,1,...` / None (every GPU if any, else cpu) -> one device per worker."""
    if devices is None or devices.strip() == "":
        ngpu = _cuda_count()
        base = [str(i) for i in range(ngpu)] if ngpu else ["cpu"]
    elif devices.strip().lower() == "cpu":
        base = ["cpu"]
    else:
        base = [d.strip() for d in devices.split(",") if d.strip()]
        if not base or not all(d.isdigit() for d in base):
            raise UserError(f"--devices {devices!r}: expected 'cpu' or GPU indices like 0,1")
    n = workers if workers is not None else (len(base) if base != ["cpu"] else 1)
    if n < 1:
        raise UserError(f"--workers {workers}: need at least 1")
    return [base[i % len(base)] for i in range(n)]


def _cuda_count() -> int:
    # Counting GPUs without importing torch in the launcher (so workers still choose their own device).
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        return len([d for d in visible.split(",") if d.strip()])
    try:
        return len([p for p in Path("/proc/driver/nvidia/gpus").iterdir()])
    except OSError:
        return 0


def cpu_threads(workers: int) -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, workers))


def start_workers(specs: Sequence[WorkerSpec], *, events: Any) -> list[mp.process.BaseProcess]:
    ctx = mp.get_context("spawn")  # fork would copy open storage connections and torch threads
    procs = []
    for s in specs:
        p = ctx.Process(target=worker_main, args=(s, events), name=f"i2ploc-worker-{s.index}", daemon=False)
        p.start()
        procs.append(p)
    return procs


def event_queue() -> Any:
    return mp.get_context("spawn").Queue()
