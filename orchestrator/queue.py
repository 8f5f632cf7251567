"""Work distribution: a study's runs as enqueued trials of an Optuna study, pulled by workers.

The queue is an Optuna study (`study:<name>`) in a storage (orchestrator.storage) holding one
WAITING trial per run to do, with user attrs {config_hash, row, seed, config}. A worker pops a
waiting trial by switching it WAITING -> RUNNING, which the storage grants to exactly one
process (the same atomic step `Study.ask` uses to pop; we call it directly so that an empty
queue never creates stray trials). Why Optuna and not a queue of our own: the same storage
works on one machine (journal file, no server) and across machines (PostgreSQL).

The queue is bookkeeping, not a search: it lives apart from tuning (orchestrator.storage: its own
journal file, or its own PostgreSQL schema), and its trials carry no result. A finished run's
trial is COMPLETE with the constant value 0 (Optuna wants a value there), so that even a dashboard
opened on the queue itself picks no "best trial" by a metric; the run's metrics (test included)
are in MLflow, its run id and outcome in the trial's user attrs.

Guarantees, and how:
- A finished run is never run again: before a run starts, the worker asks MLflow for a FINISHED
  run with the same config hash in the study's experiment.
- No run executes twice at once: a popped trial only runs when it is the lowest-numbered
  WAITING/live-RUNNING trial of its config hash (duplicates can appear when two launches sync
  the queue at the same time); the others are PRUNED as duplicates.
- A dead worker releases its run: every running trial carries a lease (orchestrator.workers:
  host, pid, heartbeat, shared with the tuner). Stale trials are failed and re-enqueued; the next
  worker resumes the run from `run_dir/last.pt` inside the same MLflow run.
- A stopped worker hands its run back: on a stop signal (preemption, a time limit, Ctrl-C) the
  run checkpoints after its current step, its trial ends with outcome `preempted` and a copy goes
  back in the queue at once, so that any worker, on any host, resumes it (from the artifact store
  when that host has no run folder of it: orchestrator.checkpoint_sync).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import platform
import shutil
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.exceptions import UpdateFinishedTrialError
from optuna.trial import FrozenTrial, TrialState

from orchestrator import optuna_access as oa
from orchestrator import tags as T
from orchestrator import workers as w
from orchestrator.active_time import ACTIVE_FILE, ActiveClock, record_active_time
from orchestrator.config import HASH_PATTERN, RunConfig, config_hash
from orchestrator.data.lineage import CurrentDigests
from orchestrator.errors import UserError
from orchestrator.repair import close_orphans
from orchestrator.stop import Preempted
from orchestrator.storage import CORE_ATTRS, QUEUE_STUDY_PREFIX, QueueStorage, open_storage
from orchestrator.study import PlannedRun
from orchestrator.workers import A_BEAT, A_HOST, A_OUTCOME, A_PID, A_WORKER, RELEASED

log = logging.getLogger(__name__)

# user-attr keys of a queue trial (the lease keys A_HOST, A_PID, A_WORKER, A_BEAT are the workers')
A_HASH, A_ROW, A_SEED, A_CONFIG, A_ATTEMPT = CORE_ATTRS + ("attempt",)
A_RUN_ID, A_ERROR, A_DURATION = "run_id", "error", "duration_s"
# outcomes (user attr `outcome` of a finished queue trial); RELEASED is the workers'
FINISHED, FAILED, KILLED, DUPLICATE, ALREADY_DONE, INTERRUPTED, PREEMPTED = (
    "FINISHED", "FAILED", "KILLED", "duplicate", "already-finished", "interrupted", "preempted")
DONE_VALUE = 0.0  # the value of every COMPLETE queue trial: a marker, never a metric
__all__ = ["A_BEAT", "A_HOST", "A_PID", "A_WORKER", "Job", "Queue", "RELEASED", "StudyWorkerSpec", "WorkerEvent",
           "queue_name", "start_workers", "worker_main"]

optuna.logging.set_verbosity(optuna.logging.WARNING)


def queue_name(study: str) -> str:
    return f"{QUEUE_STUDY_PREFIX}{study}"


A_SET = "set"  # queue study user attr: the --set of the `study run` that last filled it (JSON)


def overrides_text(overrides: Mapping[str, Any]) -> str:
    """A --set as canonical JSON (what the queue and the parent run record)."""
    return json.dumps(dict(overrides), sort_keys=True)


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

    # ------------------------------------------------------------------ the launch's --set
    def check_overrides(self, overrides: Mapping[str, Any], *, joining: bool) -> None:
        """`study run` records its --set on the queue; `study work` must join with the same one, or it
        would add the configs of another variant of the study to the queue (UserError, nothing written)."""
        text = overrides_text(overrides)
        recorded = self.optuna.user_attrs.get(A_SET)
        if not joining:
            if recorded != text:
                self.optuna.set_user_attr(A_SET, text)
            return
        if recorded is not None and recorded != text:
            want = " ".join(f"--set {k}={json.dumps(v)}" for k, v in json.loads(recorded).items())
            raise UserError(f"study {self.study_name}: its queue was filled by `study run` "
                            + (f"with {want}; join it with the same --set" if want else
                               "without --set; join it without --set"))

    # ------------------------------------------------------------------ reading
    def trials(self, states: Sequence[TrialState] | None = None) -> list[FrozenTrial]:
        return self.storage.get_all_trials(self.study_id, deepcopy=False, states=tuple(states) if states else None)

    def is_stale(self, t: FrozenTrial, *, now: float | None = None) -> bool:
        return w.is_stale(t, host=self.host, grace_s=self.qs.grace_s, now=now)

    def counts(self, *, finished_hashes: Iterable[str] = (), only: Iterable[str] | None = None) -> dict[str, int]:
        """done / running / pending / failed, one per config hash (the latest trial of a hash decides);
        `only`: just these hashes (a launch's own runs: the queue also holds other --set variants')."""
        latest: dict[str, FrozenTrial] = {}
        keep = set(only) if only is not None else None
        for t in self.trials():
            h = t.user_attrs.get(A_HASH)
            if keep is not None and h not in keep:
                continue
            if h and t.user_attrs.get(A_OUTCOME) not in (DUPLICATE,):
                latest[h] = t
        out = {"done": 0, "running": 0, "pending": 0, "failed": 0}
        done = set(finished_hashes)
        for h, t in latest.items():
            if h in done or t.user_attrs.get(A_OUTCOME) in (FINISHED, ALREADY_DONE):
                out["done"] += 1
            elif t.state == TrialState.RUNNING:
                out["running"] += 1
            elif t.state == TrialState.WAITING or t.user_attrs.get(A_OUTCOME) in (RELEASED, INTERRUPTED, PREEMPTED):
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
        released = []
        for t in w.release_stale(self.optuna, host=self.host, grace_s=self.qs.grace_s):
            attrs = t.user_attrs
            log.warning("worker %s of run %s (%s seed %s) is gone: run re-queued",
                        attrs.get(A_WORKER, "?"), attrs.get(A_HASH), attrs.get(A_ROW), attrs.get(A_SEED))
            self.requeue(attrs)
            released.append(t.number)
        return released

    def requeue(self, attrs: Mapping[str, Any]) -> None:
        """A fresh WAITING copy of a trial whose run is not done (its next attempt)."""
        keep = {k: attrs[k] for k in CORE_ATTRS if k in attrs}
        self.optuna.enqueue_trial(params={}, user_attrs={**keep, A_ATTEMPT: int(attrs.get(A_ATTEMPT, 1)) + 1})

    # ------------------------------------------------------------------ working
    def pop(self, *, worker: str) -> Job | None:
        """Take one waiting trial (exactly one process gets each) and lease it to this process. Runs
        that were started before (a preempted or released run's next attempt) go first: their
        checkpoints hold work already done, and a study ends sooner when they finish first."""
        waiting = sorted(self.trials(states=(TrialState.WAITING,)),
                         key=lambda t: (int(t.user_attrs.get(A_ATTEMPT, 1)) <= 1, t.number))
        for t in waiting:
            try:
                if not self.storage.set_trial_state_values(oa.trial_id(t), state=TrialState.RUNNING):
                    continue
            except UpdateFinishedTrialError:
                continue
            w.lease(self.storage, oa.trial_id(t), worker=worker, host=self.host, native=self.native)
            attrs = t.user_attrs
            if not HASH_PATTERN.fullmatch(str(attrs.get(A_HASH, ""))):  # it names the run's folder
                self.finish_trial(oa.trial_id(t), state=TrialState.FAIL, outcome=FAILED,
                                  error=f"queued config hash is not 12 hex digits, got {attrs.get(A_HASH)!r}")
                continue
            try:
                cfg = RunConfig.model_validate(json.loads(attrs[A_CONFIG]))
            except Exception as err:  # a trial written by an incompatible version of the config schema
                self.finish_trial(oa.trial_id(t), state=TrialState.FAIL, outcome=FAILED,
                                  error=f"config of queued run does not validate here: {str(err).splitlines()[0]}")
                continue
            if config_hash(cfg) != attrs[A_HASH]:
                self.finish_trial(oa.trial_id(t), state=TrialState.FAIL, outcome=FAILED,
                                  error="config hash differs on this worker (different code version?)")
                continue
            return Job(trial_id=oa.trial_id(t), number=t.number, config_hash=attrs[A_HASH], row=attrs[A_ROW],
                       seed=int(attrs[A_SEED]), config=cfg)
        return None

    def is_duplicate(self, job: Job) -> bool:
        """Another waiting or live trial of the same config with a lower number owns this run."""
        for t in self.trials(states=(TrialState.WAITING, TrialState.RUNNING)):
            if t.user_attrs.get(A_HASH) == job.config_hash and t.number < job.number:
                if t.state == TrialState.WAITING or not self.is_stale(t):
                    return True
        return False

    @property
    def native(self) -> bool:
        """Does the storage keep Optuna's own heartbeat (RDB)?"""
        return self.qs.heartbeat_s is not None

    def has_live_running(self) -> bool:
        return any(not self.is_stale(t) for t in self.trials(states=(TrialState.RUNNING,)))

    def finish_trial(self, trial_id: int, *, state: TrialState, outcome: str, run_id: str | None = None,
                     error: str | None = None, duration_s: float | None = None) -> bool:
        """Record the outcome on the trial; False when the trial was already finished (released as stale)."""
        try:
            w.set_attrs(self.storage, trial_id,
                        {A_OUTCOME: outcome, A_RUN_ID: run_id, A_ERROR: error, A_DURATION: duration_s})
            values = [DONE_VALUE] if state == TrialState.COMPLETE else None
            self.storage.set_trial_state_values(trial_id, state=state, values=values)
            return True
        except UpdateFinishedTrialError:
            return False


# ---------------------------------------------------------------------------- the study worker
@dataclass(frozen=True, kw_only=True)
class StudyWorkerSpec(w.WorkerSpec):
    """A study worker: the shared worker settings plus the study it pulls runs of."""

    study: str
    experiment: str


@dataclass
class WorkerEvent:
    worker: int
    kind: str  # "start" | "step" | "epoch" | "end" | "exit"
    row: str = ""
    seed: int = 0
    config_hash: str = ""
    epoch: int = 0
    epochs: int = 0
    status: str = ""
    duration_s: float = 0.0
    error: str = ""
    time: float = field(default_factory=time.time)
    loss: float | None = None  # "epoch": the epoch's mean training loss
    metric: float | None = None  # "epoch": validation R@1
    batch: int = 0  # "step": micro-batches done in the epoch ...
    batches: int = 0  # ... of this many
    resumed_from: int = 0  # "start": the epoch the run resumes after (0: from the beginning)


def worker_main(spec: StudyWorkerSpec, events: Any = None, gate: Any = None) -> int:
    """A worker process: pull runs until the queue is empty and nobody else is running. Returns #failed.

    With a `gate`, the worker was started before the launcher filled the queue (so that importing
    torch overlaps the launcher's own set-up): it waits there for the parent run id.
    """
    run_fn = w.prepare_process(spec)  # device and threads bound before torch is imported anywhere here

    if gate is not None:
        try:
            parent_run_id = w.wait_gate(gate)
        except KeyboardInterrupt:  # Ctrl-C before the launch began: nothing to clean up
            return 0
        if parent_run_id is None:
            return 0
        spec = dataclasses.replace(spec, parent_run_id=parent_run_id)

    queue = Queue(open_storage(spec.storage_url, study=spec.study, **spec.storage_kwargs()), study=spec.study)
    name = w.worker_name(spec.index, host=queue.host)
    emit = _emitter(events, spec.index)
    failed = 0
    try:
        while not w.stop_requested():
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
            if _done_else_fresh_start(job, spec=spec):
                queue.finish_trial(job.trial_id, state=TrialState.PRUNED, outcome=ALREADY_DONE)
                continue
            if not _run_job(job, spec=spec, queue=queue, run_fn=run_fn, emit=emit):
                failed += 1
    except Preempted:
        log.info("worker %d stopped: its run is checkpointed and back in the queue", spec.index)
    except KeyboardInterrupt:
        log.warning("worker %d interrupted", spec.index)
    finally:
        emit(WorkerEvent(worker=spec.index, kind="exit"))
    return failed


def _done_else_fresh_start(job: Job, *, spec: StudyWorkerSpec) -> bool:
    """Whether a FINISHED run of the job's config trained on its data as the data is now. Attempts
    that trained on data that has changed since (regenerated in place) are not resumed: the run's
    folder (checkpoints, its clock) is cleared and the run starts afresh in a new MLflow run."""
    from orchestrator import tracking

    runs = tracking.find_runs(experiment=spec.experiment, tags={T.CONFIG_HASH: job.config_hash})
    data = CurrentDigests.for_runs([job])
    if any(r.status == "FINISHED" and data.current_run(r) for r in runs):
        return True
    stale = [r.run_id for r in runs if not data.current_run(r)]
    run_dir = Path(spec.checkpoints) / spec.study / job.config_hash
    if stale and run_dir.exists():
        log.warning("run %s: its earlier attempt(s) %s trained on data that has changed since (or in another "
                    "precision than the config trains in here): starting afresh",
                    job.config_hash, ", ".join(stale))
        shutil.rmtree(run_dir)
    return False


def _run_job(job: Job, *, spec: StudyWorkerSpec, queue: Queue, run_fn: Callable[..., Any],
             emit: Callable[[WorkerEvent], None]) -> bool:
    """Execute one run under a heartbeat; record its outcome on the trial. True when it finished."""
    epochs = job.config.train.epochs
    run_dir = Path(spec.checkpoints) / spec.study / job.config_hash
    emit(WorkerEvent(worker=spec.index, kind="start", row=job.row, seed=job.seed, config_hash=job.config_hash,
                     epochs=epochs, resumed_from=_local_epoch(run_dir)))
    ids = {"worker": spec.index, "row": job.row, "seed": job.seed, "config_hash": job.config_hash, "epochs": epochs}
    last_step = {"t": 0.0}

    def on_epoch(epoch: int, metrics: Mapping[str, float]) -> None:
        emit(WorkerEvent(kind="epoch", epoch=epoch, loss=metrics.get("train/epoch_loss"),
                         metric=metrics.get("val/recall@1"), **ids))

    def on_step(epoch: int, batch: int, batches: int) -> None:
        now = time.monotonic()
        if now - last_step["t"] >= 1.0 or batch == batches:  # progress within an epoch, about once a second
            last_step["t"] = now
            emit(WorkerEvent(kind="step", epoch=epoch, batch=batch, batches=batches, **ids))

    t0 = time.monotonic()
    clock = ActiveClock(run_dir / ACTIVE_FILE)

    def hand_back(stop: BaseException) -> None:
        clock.save()
        if isinstance(stop, Preempted):
            # Checkpointed after a step: hand the run back now, so that any worker (any host) resumes it.
            trial = queue.storage.get_trial(job.trial_id)
            if queue.finish_trial(job.trial_id, state=TrialState.FAIL, outcome=PREEMPTED,
                                  error=stop.reason, duration_s=time.monotonic() - t0):
                queue.requeue(trial.user_attrs)
            emit(WorkerEvent(kind="end", status=PREEMPTED, error=stop.reason, **ids))
        else:  # Ctrl-C twice: the run resumes from its last checkpoint when the study is run again
            queue.finish_trial(job.trial_id, state=TrialState.FAIL, outcome=INTERRUPTED,
                               duration_s=time.monotonic() - t0)
            emit(WorkerEvent(kind="end", status=INTERRUPTED, **ids))

    try:
        with w.leased(queue.storage, job.trial_id, every=spec.heartbeat_s, native=queue.native,
                      on_stop=hand_back, on_beat=clock.save):
            outcome = run_fn(
                job.config,
                run_dir=run_dir,
                experiment=spec.experiment,
                run_name=f"{job.row} seed={job.seed}",
                tags={T.ROW: job.row, T.SEED: str(job.seed), T.CONFIG_HASH: job.config_hash, T.STUDY: spec.study},
                parent_run_id=spec.parent_run_id,
                epoch_callback=on_epoch,
                step_callback=on_step,
                checkpoint_every_s=spec.checkpoint_every_s,
                quiet=True,
            )
    except Exception as err:  # a bug in the run function: record it, the study goes on
        clock.save()
        log.exception("run %s (%s seed %d) raised", job.config_hash, job.row, job.seed)
        queue.finish_trial(job.trial_id, state=TrialState.FAIL, outcome=FAILED, error=f"{type(err).__name__}: {err}",
                           duration_s=time.monotonic() - t0)
        emit(WorkerEvent(worker=spec.index, kind="end", row=job.row, seed=job.seed, config_hash=job.config_hash,
                         status=FAILED, error=str(err)))
        return False
    record_active_time(outcome.run_id, clock=clock)
    close_orphans(experiment=spec.experiment, config_hash=job.config_hash, keep=outcome.run_id)
    ok = outcome.status == "FINISHED"
    # In a study nothing stops a run on purpose, so KILLED means interrupted: run it again later.
    status = INTERRUPTED if outcome.status == "KILLED" else outcome.status
    recorded = queue.finish_trial(
        job.trial_id, state=TrialState.COMPLETE if ok else TrialState.FAIL,
        outcome=status, run_id=outcome.run_id, error=outcome.error, duration_s=outcome.duration_s,
    )
    if not recorded:
        log.warning("run %s finished after its lease was released (another worker may have resumed it)",
                    job.config_hash)
    emit(WorkerEvent(worker=spec.index, kind="end", row=job.row, seed=job.seed, config_hash=job.config_hash,
                     status=outcome.status, duration_s=outcome.duration_s, error=outcome.error or ""))
    return ok


def _local_epoch(run_dir: Path) -> int:
    """The epoch a run folder's checkpoint reached (0 without one); for the start line only."""
    if not (run_dir / "last.pt").is_file():
        return 0
    try:
        from orchestrator.train.checkpoint import load_resumable

        ckpt = load_resumable(run_dir)
        return int(ckpt["epoch"]) if ckpt else 0
    except Exception:
        return 0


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


def start_workers(specs: Sequence[StudyWorkerSpec], *, events: Any, gate: Any = None) -> list[Any]:
    return w.spawn(worker_main, [(s, events, gate) for s in specs], name="i2ploc-worker")
