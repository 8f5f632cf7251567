"""Launching a study: plan -> queue -> workers -> report, under one parent MLflow run.

The only module that depends on the queue, the report and the tracking store together; the
study modules below it are pure, the CLI above it only parses and renders.
"""

from __future__ import annotations

import contextlib
import logging
import os
import platform
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from optuna.trial import TrialState

from orchestrator import queue as q
from orchestrator import repair, tracking
from orchestrator import tags as T
from orchestrator import workers as w
from orchestrator.data.lineage import CurrentDigests
from orchestrator.stop import signal_name
from orchestrator.storage import default_journal_path, open_storage
from orchestrator.study import PlanEntry, RunRecord, Study, make_plan

log = logging.getLogger(__name__)


@dataclass
class WorkerView:
    device: str
    row: str = ""
    seed: int = 0
    config_hash: str = ""
    epoch: int = 0  # epochs done
    epochs: int = 0
    started: float = 0.0
    state: str = "starting"  # starting | running | idle | exited
    resumed_from: int = 0  # the epoch this attempt started after
    batch: int = 0  # micro-batches done in the epoch in progress ...
    batches: int = 0  # ... of this many
    loss: float | None = None  # the last epoch's mean training loss
    metric: float | None = None  # the last epoch's validation R@1

    def eta_s(self, *, now: float) -> float | None:
        """Seconds left for this run, from this attempt's pace (epochs and the epoch in progress)."""
        if self.state != "running" or not self.epochs:
            return None
        frac_epoch = self.batch / self.batches if self.batches else 0.0
        done = (self.epoch - self.resumed_from) + frac_epoch
        if done <= 0:
            return None
        return (now - self.started) / done * max(0.0, self.epochs - self.epoch - frac_epoch)


@dataclass
class Snapshot:
    """What the live view shows: study counts and each local worker's current run."""

    study: str
    total: int
    done: int = 0
    running: int = 0
    pending: int = 0
    failed: int = 0
    workers: dict[int, WorkerView] = field(default_factory=dict)
    started: float = 0.0
    last_events: list[str] = field(default_factory=list)
    # Every start / epoch / end as one plain line, oldest first (what a log file gets: `study run`
    # piped, a Slurm task); the CLI prints those it has not printed yet.
    log_lines: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class RunLine:
    """One run of the study as the launch leaves it (the end summary)."""

    row: str
    seed: int
    config_hash: str
    state: str  # FINISHED / FAILED / KILLED / RUNNING / not run
    run_id: str | None
    test_recall_at_1: float | None


@dataclass(frozen=True)
class LaunchResult:
    study: str
    total: int  # unique runs in the study
    finished: int  # FINISHED in MLflow after this launch
    executed: int  # runs this launch executed to the end (FINISHED or FAILED)
    failed: tuple[tuple[str, int, str, str], ...]  # (row, seed, config_hash, reason) of unfinished runs
    wall_s: float
    runs_s: float  # the runs' own time (sum of RunOutcome.duration_s)
    parent_run_id: str | None
    workers: int
    runs: tuple[RunLine, ...] = ()

    @property
    def complete(self) -> bool:
        return self.finished == self.total

    @property
    def overhead_per_run_s(self) -> float | None:
        """(wall time x workers - runs' own time) / runs executed: what orchestration costs per run."""
        if not self.executed:
            return None
        return (self.wall_s * self.workers - self.runs_s) / self.executed


def finished_hashes(study: Study, *, warn: bool = False) -> set[str]:
    """Config hashes with a FINISHED run on the study's data as it is now (see CurrentDigests);
    `warn`: say how many finished runs trained on data that has changed since."""
    data, done, stale = CurrentDigests.for_runs(study.unique_runs()), set(), 0
    for r in tracking.find_runs(experiment=study.name):
        if r.status == "FINISHED":
            if data.current_run(r):
                done.add(r.tags.get(T.CONFIG_HASH, ""))
            else:
                stale += 1
    if warn:
        _warn_changed_data(study, stale)
    return done


def _warn_changed_data(study: Study, stale: int) -> None:
    if stale:
        log.warning("%d finished run(s) of %s trained on data that has changed since (dataset digest) or in another "
                    "precision than their config trains in here (tag i2ploc.precision): "
                    "they no longer count as done and run again", stale, study.name)


def run_records(study: Study) -> list[RunRecord]:
    """The tracking store's child runs of the study (oldest first) as RunRecords. FINISHED runs that
    trained on other data than the study's folders hold now are left out (with a warning): their
    configs are pending again."""
    out, data, stale = [], CurrentDigests.for_runs(study.unique_runs()), 0
    for r in tracking.find_runs(experiment=study.name):
        h = r.tags.get(T.CONFIG_HASH)
        if not h or r.tags.get(T.KIND) == T.LAUNCH_KIND:
            continue
        if r.status == "FINISHED" and not data.current_run(r):
            stale += 1
            continue
        duration = r.active_seconds
        out.append(RunRecord(run_id=r.run_id, config_hash=h, status=r.status, duration_s=duration,
                             metrics=r.metrics, tags=r.tags))
    _warn_changed_data(study, stale)
    return out


def plan_study(study: Study, *, storage: str | None = None, queue_dir: Path | None = None) -> list[PlanEntry]:
    """The plan, with MLflow's view corrected by the queue's: a RUNNING MLflow run whose worker is
    gone (kill -9) is pending (it resumes from its checkpoint on the next `study run`). Ghost
    launches (their launcher was killed) are closed on the way."""
    repair.repair_study(study)
    plan = make_plan(study, records=run_records(study))
    live = _live_hashes(study, storage=storage, queue_dir=queue_dir)
    if live is None:
        return plan
    return [PlanEntry(run=e.run, state="pending", also_rows=e.also_rows, duration_s=e.duration_s,
                      estimated=e.estimated, run_id=e.run_id)
            if e.state == "running" and e.run.config_hash not in live else e for e in plan]


def _live_hashes(study: Study, *, storage: str | None, queue_dir: Path | None) -> set[str] | None:
    if storage is None and not default_journal_path(study.name, root=queue_dir).exists():
        return None  # never queued here: nothing to correct (and plan creates no files)
    queue = q.Queue(open_storage(storage, study=study.name, queue_dir=queue_dir), study=study.name)
    return {t.user_attrs.get(q.A_HASH, "") for t in queue.trials(states=(TrialState.RUNNING,))
            if not queue.is_stale(t)}


def run_study(
    study: Study,
    *,
    workers: int | None = None,
    devices: str | None = None,
    storage: str | None = None,
    queue_dir: Path | None = None,
    checkpoints: Path | None = None,
    run_fn: w.RunFn | None = None,
    checkpoint_every_s: float | None = w.CHECKPOINT_EVERY_S,
    on_update: Any = None,
    poll_s: float = 0.5,
    grace_s: int | None = None,
    launch: Literal["run", "work"] = "run",
    log_report: bool = True,
) -> LaunchResult:
    """Run what is missing: sync the queue, start one worker per device slot, watch, report.

    `launch="run"` re-queues runs that failed before (retry); `"work"` joins an existing queue
    and only adds what nobody queued. A parent MLflow run records the launch (study file as
    artifact, the report table as Markdown and CSV); none is made when nothing is left to run.
    A stop (Ctrl-C, or the launcher's signals: workers.LauncherStop) is forwarded to the workers,
    which checkpoint and hand their runs back; the parent ends KILLED and the stop is re-raised.
    """
    t0 = time.time()
    slots = w.parse_devices(devices, workers=workers)
    qs = open_storage(storage, study=study.name, queue_dir=queue_dir, **({"grace_s": grace_s} if grace_s else {}))
    queue = q.Queue(qs, study=study.name)
    queue.check_overrides(study.overrides, joining=launch == "work")  # before anything is written
    repair.repair_study(study, grace_s=qs.grace_s, checkpoints=checkpoints or w.CHECKPOINTS)
    done_before = finished_hashes(study, warn=True)
    runs = study.unique_runs()
    todo = [r for r in runs if r.config_hash not in done_before]
    if not todo:
        return LaunchResult(study=study.name, total=len(runs), finished=len(runs), executed=0, failed=(),
                            wall_s=time.time() - t0, runs_s=0.0, parent_run_id=None, workers=len(slots))

    # The workers start first and import torch while this process creates the parent run and fills
    # the queue; they wait at the gate for the parent run's id (or a stop when set-up fails).
    threads = w.cpu_threads(len(slots))
    visible = w.visible_gpus()
    specs = [q.StudyWorkerSpec(index=i, device=d, gpu=w.physical_gpu(d, visible=visible), threads=threads,
                               study=study.name, storage_url=storage,
                               queue_dir=str(queue_dir) if queue_dir else None, experiment=study.name,
                               parent_run_id=None, checkpoints=str(checkpoints or w.CHECKPOINTS),
                               run_fn=run_fn or w.default_run_fn, tracking_uri=tracking.tracking_uri(),
                               grace_s=grace_s, checkpoint_every_s=checkpoint_every_s)
             for i, d in enumerate(slots)]
    events, gate = w.event_queue(), w.gate()
    procs = q.start_workers(specs, events=events, gate=gate)
    parent_id, parent = None, None
    try:
        parent = tracking.start_run(
            experiment=study.name, run_name=launch_run_name(study, launch=launch),
            tags={T.KIND: T.LAUNCH_KIND, T.STUDY: study.name, T.HOST: platform.node(), T.STORAGE: qs.kind,
                  T.WORKERS: str(len(slots)), T.LAUNCH_PID: str(os.getpid()), T.HEARTBEAT: f"{t0:.0f}",
                  **({T.SET: q.overrides_text(study.overrides)} if study.overrides else {})},
            description=tracking.study_description(study.spec.description, path=study.path))
        parent.log_artifact(study.path)
        parent.log_params({"study.runs": len(runs), "study.todo": len(todo), "study.workers": len(slots),
                           "study.devices": ",".join(slots),
                           **({"study.set": q.overrides_text(study.overrides)} if study.overrides else {})})
        queue.sync(todo, finished=done_before, retry_failed=launch == "run")
        parent_id = parent.run_id
    except BaseException as err:
        w.open_gate(gate, None, workers=len(procs))  # the workers stop at the gate
        w.stop(procs)  # ... or are stopped (a signal during set-up): no worker outlives this launch
        if parent is not None:
            with contextlib.suppress(Exception):
                parent.terminate(status="KILLED" if isinstance(err, KeyboardInterrupt) else "FAILED",
                                 error=f"set-up of the launch stopped: {type(err).__name__}")
        raise
    w.open_gate(gate, parent_id, workers=len(procs))
    snap = Snapshot(study=study.name, total=len(runs), started=t0,
                    workers={s.index: WorkerView(device=s.device) for s in specs})
    mine = {r.config_hash for r in runs}
    progress = {"runs_s": 0.0, "executed": 0, "last_count": 0.0, "last_beat": time.time()}

    def tick(alive: list[bool]) -> None:
        while True:
            try:
                ev = events.get_nowait()
            except Exception:  # queue.Empty; the exact class lives in the stdlib `queue` module
                break
            progress["runs_s"], progress["executed"] = _apply_event(
                snap, ev, runs_s=progress["runs_s"], executed=int(progress["executed"]))
        for i, (p, up) in enumerate(zip(procs, alive, strict=True)):
            if not up and snap.workers[i].state != "exited":
                snap.workers[i].state = "exited"
                if p.exitcode not in (0, None):
                    snap.last_events.append(f"worker {i} died (exit code {p.exitcode}); its run is re-queued")
        if time.time() - progress["last_count"] > 1.0 or not any(alive):
            snap.__dict__.update(queue.counts(finished_hashes=done_before, only=mine))
            progress["last_count"] = time.time()
        if time.time() - progress["last_beat"] > w.HEARTBEAT_S:  # this launch is alive (for other hosts)
            with contextlib.suppress(Exception):
                parent.set_tags({T.HEARTBEAT: f"{time.time():.0f}"})
            progress["last_beat"] = time.time()
        if on_update is not None:
            on_update(snap)

    try:
        w.supervise(procs, tick=tick, poll_s=poll_s)
    except KeyboardInterrupt as stop:
        with contextlib.suppress(Exception):
            tick([p.is_alive() for p in procs])  # the workers' last words (their runs' end lines)
        why = (f"stopped by {signal_name(stop.signum)}" if isinstance(stop, w.LauncherStop) else "interrupted")
        parent.terminate(status="KILLED", error=why)
        raise
    finally:
        events.close()

    runs_s, executed = progress["runs_s"], int(progress["executed"])
    done_after = finished_hashes(study)
    trials = {t.user_attrs.get(q.A_HASH): t for t in queue.trials()}
    failed = tuple((r.row, r.seed, r.config_hash, _reason(trials.get(r.config_hash)))
                   for r in runs if r.config_hash not in done_after)
    result = LaunchResult(study=study.name, total=len(runs), finished=sum(r.config_hash in done_after for r in runs),
                          executed=executed, failed=failed, wall_s=time.time() - t0, runs_s=runs_s,
                          parent_run_id=parent.run_id, workers=len(slots), runs=run_lines(study))
    metrics = {T.STUDY_WALL: result.wall_s, T.STUDY_RUNS_TIME: runs_s, T.STUDY_EXECUTED: float(executed),
               T.STUDY_FINISHED: float(result.finished), T.STUDY_TOTAL: float(result.total)}
    if result.overhead_per_run_s is not None:
        metrics[T.STUDY_OVERHEAD] = result.overhead_per_run_s
    parent.log_metrics(metrics, step=0)
    if log_report:
        _log_report(study, parent)
    parent.terminate(status="FINISHED" if result.complete else "FAILED",
                     error=None if result.complete else f"{len(failed)} of {len(runs)} runs not finished")
    return result


def launch_run_name(study: Study, *, launch: str) -> str:
    """A launch parent's name: study, --set variant and time (`demo run 2026-12-18 21:50`)."""
    variant = " ".join(f"{k}={v}" for k, v in study.overrides.items()) if study.overrides else ""
    return " ".join(x for x in (study.name, f"[{variant}]" if variant else "", launch,
                                time.strftime("%Y-%m-%d %H:%M:%S")) if x)


def run_lines(study: Study) -> tuple[RunLine, ...]:
    """Every planned run's state, test R@1 and MLflow run id (a FINISHED run on current data wins,
    else the latest attempt)."""
    data = CurrentDigests.for_runs(study.unique_runs())
    by_hash: dict[str, Any] = {}
    for r in tracking.find_runs(experiment=study.name):
        h = r.tags.get(T.CONFIG_HASH)
        if not h or r.tags.get(T.KIND, T.TRAIN_KIND) != T.TRAIN_KIND:
            continue
        best = by_hash.get(h)
        current = r.status == "FINISHED" and data.current_run(r)
        if best is None or current or not (best.status == "FINISHED" and data.current_run(best)):
            by_hash[h] = r
    out = []
    for p in study.unique_runs():
        r = by_hash.get(p.config_hash)
        state = ("FINISHED" if r.status == "FINISHED" and data.current_run(r) else r.status) if r else "not run"
        r1 = r.metrics.get("test/recall@1") if r and state == "FINISHED" else None
        out.append(RunLine(row=p.row, seed=p.seed, config_hash=p.config_hash, state=state,
                           run_id=r.run_id if r else None, test_recall_at_1=r1))
    return tuple(out)


def _reason(trial: Any) -> str:
    """Why a run is not finished, from its latest queue trial."""
    if trial is None:
        return "not run"
    if trial.state == TrialState.RUNNING:
        return "interrupted (its worker is gone; resumes from its checkpoint next time)"
    if trial.state == TrialState.WAITING:
        return "not run (still queued)"
    return str(trial.user_attrs.get(q.A_ERROR) or trial.user_attrs.get(q.A_OUTCOME) or "not run")


def _apply_event(snap: Snapshot, ev: Any, *, runs_s: float, executed: int) -> tuple[float, int]:
    w = snap.workers.setdefault(ev.worker, WorkerView(device="?"))
    name = f"{ev.row} seed {ev.seed} ({ev.config_hash})"
    stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(ev.time))
    if ev.kind == "start":
        w.row, w.seed, w.config_hash, w.epochs = ev.row, ev.seed, ev.config_hash, ev.epochs
        w.epoch = w.resumed_from = getattr(ev, "resumed_from", 0)
        w.started, w.state, w.batch, w.batches, w.loss, w.metric = ev.time, "running", 0, 0, None, None
        resumed = f", resuming after epoch {w.resumed_from}" if w.resumed_from else ""
        snap.log_lines.append(f"{stamp} w{ev.worker} start {name}: {ev.epochs} epochs{resumed}")
    elif ev.kind == "step":
        w.batch, w.batches = ev.batch, ev.batches
    elif ev.kind == "epoch":
        w.epoch, w.batch = ev.epoch, 0
        w.loss, w.metric = getattr(ev, "loss", None), getattr(ev, "metric", None)
        if ev.epoch > 0:  # epoch 0 is the untrained model's validation
            eta = w.eta_s(now=ev.time)
            parts = [f"epoch {ev.epoch}/{w.epochs}"]
            if w.loss is not None:
                parts.append(f"loss {w.loss:.4f}")
            if w.metric is not None:
                parts.append(f"val R@1 {w.metric:.3f}")
            parts.append(f"elapsed {hms(ev.time - w.started)}")
            parts.append(f"ETA {hms(eta) if eta is not None else '?'}")
            snap.log_lines.append(f"{stamp} w{ev.worker} {name} " + " ".join(parts))
    elif ev.kind == "end":
        w.state = "idle"
        detail = f" - {ev.error.splitlines()[0]}" if ev.error else ""
        snap.last_events.append(f"{name}: {ev.status}{detail}")
        took = f" in {hms(ev.duration_s)}" if ev.duration_s else ""
        snap.log_lines.append(f"{stamp} w{ev.worker} end {name}: {ev.status}{took}{detail}")
        if ev.status in ("FINISHED", "FAILED"):
            runs_s += ev.duration_s
            executed += 1
    elif ev.kind == "exit":
        w.state = "exited"
    del snap.last_events[:-5]
    return runs_s, executed


def hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def _log_report(study: Study, parent: Any) -> None:
    """The study's table on the parent run, as Markdown and CSV (best effort: a report bug must not
    hide the runs' results)."""
    try:
        from orchestrator import report

        results = report.load_results(study)
        table = report.compute_report(study, results=results, params=report.row_parameters(study))
        parent.log_text(report.render(table, fmt="md"), artifact_file="report.md")
        tracking.log_file_text(parent, text=report.render(table, fmt="csv"), name="report.csv")
    except Exception:
        log.exception("could not build the report for the parent run")
        return
    try:  # the per-study plots: metrics per row with intervals, Recall@N of every row
        from orchestrator import diagnostics

        values, low, high, curves = report.study_plot_inputs(table, results=results)
        with tempfile.TemporaryDirectory() as tmp:
            written = diagnostics.write_study_plots(
                out_dir=Path(tmp), rows=[r.name for r in table.rows], metrics=list(table.metrics),
                values=values, low=low, high=high, curves=curves, baseline=table.baseline, study=study.name)
            for path in written.values():
                parent.log_artifact(path, artifact_path="plots")
    except Exception:
        log.exception("could not draw the study plots for the parent run")
