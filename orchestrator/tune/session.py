"""A tuning session: one tuned row at a time, its parent MLflow run, its workers (here or spawned),
the live view's snapshot and the closing summary."""

from __future__ import annotations

import contextlib
import json
import logging
import platform
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from orchestrator import repair
from orchestrator import tags as T
from orchestrator import workers as w
from orchestrator.errors import UserError
from orchestrator.storage import QueueStorage, open_storage, warn_old_queue
from orchestrator.study import Study
from orchestrator.tune.space import Target, default_params, distributions, open_study, targets
from orchestrator.tune.trial import (
    A_DEFAULT,
    A_EPOCH,
    A_RUN_IDS,
    DUPLICATE,
    PARENT_ATTR,
    SURPLUS,
    TUNE_CHECKPOINTS,
    TuneWorkerSpec,
    best_trial,
    budget_used,
    counted,
    epochs_run,
    work,
    worker_main,
)
from orchestrator.workers import A_OUTCOME, A_WORKER, RELEASED

log = logging.getLogger(__name__)
# Optuna logs 'Using an existing study ...' at INFO on its own stderr handler: in the live view that
# is noise (the session says what it resumed); warnings and errors still come through.
optuna.logging.set_verbosity(optuna.logging.WARNING)


@dataclass
class TrialView:
    number: int
    state: str  # RUNNING / WAITING / COMPLETE / PRUNED / FAIL / released / ...
    params: dict[str, Any]
    value: float | None
    epoch: int
    worker: str


@dataclass
class TuneSnapshot:
    """What the live view shows."""

    name: str
    n_trials: int | None
    steps: int
    used: int = 0
    trials: list[TrialView] = field(default_factory=list)
    best_number: int | None = None
    best_value: float | None = None
    started: float = field(default_factory=time.time)


def snapshot(study: optuna.Study, *, target: Target, n_trials: int | None, started: float | None = None
             ) -> TuneSnapshot:
    """The live view's data; `started`: when the session began (its clock; a snapshot is taken per poll)."""
    trials = study.get_trials(deepcopy=False)
    snap = TuneSnapshot(name=target.name, n_trials=n_trials, steps=target.steps, used=budget_used(trials),
                        **({"started": started} if started is not None else {}))
    for t in trials:
        outcome = t.user_attrs.get(A_OUTCOME)
        state = outcome if outcome in (RELEASED, DUPLICATE, SURPLUS) else t.state.name
        value = t.values[0] if t.values else (t.intermediate_values[max(t.intermediate_values)]
                                              if t.intermediate_values else None)
        snap.trials.append(TrialView(number=t.number, state=state, params=dict(t.params), value=value,
                                     epoch=int(t.user_attrs.get(A_EPOCH, 0)), worker=str(t.user_attrs.get(A_WORKER, ""))))
    best = best_trial(trials, direction=target.spec.direction)
    if best is not None:
        snap.best_number, snap.best_value = best.number, best.values[0]
    return snap


@dataclass(frozen=True)
class TuneResult:
    name: str
    row: str
    complete: int
    pruned: int
    failed: int
    budget_used: int
    best_number: int | None
    best_value: float | None
    best_params: dict[str, Any]
    default_value: float | None  # the enqueued default-parameter trial's value (when it completed)
    epochs_run: int  # training epochs executed by counted trials
    epochs_full: int  # what every counted trial run to the end would have cost
    parent_run_id: str
    wall_s: float
    pareto: tuple[tuple[int, tuple[float, ...]], ...] = ()  # two objectives: (trial, values) on the front

    @property
    def epochs_saved(self) -> int:
        return self.epochs_full - self.epochs_run


def summarize(study: optuna.Study, *, target: Target, parent_run_id: str, wall_s: float) -> TuneResult:
    trials = study.get_trials(deepcopy=False)
    real = [t for t in trials if counted(t) and t.state.is_finished()]
    best = best_trial(trials, direction=target.spec.direction)
    default = next((t for t in trials if t.user_attrs.get(A_DEFAULT) and t.state == TrialState.COMPLETE), None)
    pareto: tuple[tuple[int, tuple[float, ...]], ...] = ()
    if target.spec.second_objective:
        pareto = tuple((t.number, tuple(t.values)) for t in study.best_trials)
    return TuneResult(
        name=target.name, row=target.row,
        complete=sum(t.state == TrialState.COMPLETE for t in real),
        pruned=sum(t.state == TrialState.PRUNED for t in real),
        failed=sum(t.state == TrialState.FAIL for t in real),
        budget_used=budget_used(trials),
        best_number=best.number if best else None, best_value=best.values[0] if best else None,
        best_params=dict(best.params) if best else {},
        default_value=default.values[0] if default else None,
        epochs_run=sum(epochs_run(t) for t in real if t.state != TrialState.FAIL),
        epochs_full=target.steps * sum(t.state != TrialState.FAIL for t in real),
        parent_run_id=parent_run_id, wall_s=wall_s, pareto=pareto,
    )


def _parent_run(study: optuna.Study, *, target: Target, qs: QueueStorage, n_trials: int | None) -> str:
    """The tuned row's parent MLflow run: reopened when an earlier session made it, else created."""
    from orchestrator import tracking

    previous = study.user_attrs.get(PARENT_ATTR)
    if previous and tracking.get_run(previous) is not None:
        tracking.reopen_run(run_id=previous)
        return str(previous)
    overrides = json.dumps(target.study.overrides, sort_keys=True)
    parent = tracking.start_run(experiment=target.study.name, run_name=f"tune {target.row}",
                                tags={T.KIND: T.TUNE_KIND, T.STUDY: target.study.name, T.ROW: target.row,
                                      T.TUNE_STUDY: target.name, T.STORAGE: qs.kind,
                                      T.HOST: platform.node(), **({T.SET: overrides} if target.study.overrides else {})})
    study.set_user_attr(PARENT_ATTR, parent.run_id)
    if target.study.overrides:  # which base config this search ran on (the study's name only has a digest)
        study.set_user_attr("set", overrides)
    tune = target.spec
    parent.log_params({
        "tune.objective": tune.objective, "tune.direction": tune.direction,
        "tune.second_objective": tune.second_objective or "", "tune.n_trials": n_trials if n_trials else "",
        "tune.sampler": tune.sampler, "tune.sampler_seed": tune.sampler_seed, "tune.pruner": tune.pruner,
        "tune.seeds": ",".join(map(str, tune.seeds)), "tune.epochs": target.epochs,
        **({"tune.set": overrides} if target.study.overrides else {}),
        **{f"tune.space.{k}": v.model_dump_json(exclude_none=True) for k, v in tune.space.items()},
    })
    parent.log_artifact(target.study.path)
    return parent.run_id


def _tag_best(result: TuneResult, *, target: Target, study: optuna.Study) -> None:
    from orchestrator import tracking

    tracker = tracking.Tracker(run_id=result.parent_run_id)
    tags: dict[str, str] = {}
    if result.best_number is not None:
        best = study.trials[result.best_number]
        tags = {f"{T.BEST_PREFIX}trial": str(result.best_number), f"{T.BEST_PREFIX}value": f"{result.best_value}",
                f"{T.BEST_PREFIX}run_id": str(best.user_attrs.get(A_RUN_IDS, "")),
                **{f"{T.BEST_PREFIX}{k}": str(v) for k, v in result.best_params.items()}}
    tracker.set_tags(tags)
    metrics = {T.TUNE_COMPLETE: result.complete, T.TUNE_PRUNED: result.pruned, T.TUNE_FAILED: result.failed,
               T.TUNE_EPOCHS_RUN: result.epochs_run, T.TUNE_EPOCHS_SAVED: result.epochs_saved,
               T.TUNE_WALL: result.wall_s}
    if result.best_value is not None:
        metrics[T.TUNE_BEST_VALUE] = result.best_value
    if result.default_value is not None:
        metrics[T.TUNE_DEFAULT_VALUE] = result.default_value
    tracker.log_metrics({k: float(v) for k, v in metrics.items()}, step=result.budget_used)
    tracker.flush()


def run_tune(
    study: Study,
    *,
    row: str | None = None,
    n_trials: int | None = None,
    timeout_s: float | None = None,
    workers: int = 1,
    devices: str | None = None,
    storage: str | None = None,
    queue_dir: Path | None = None,
    checkpoints: Path | None = None,
    run_fn: w.RunFn | None = None,
    grace_s: int | None = None,
    on_update: Callable[[TuneSnapshot], None] | None = None,
    poll_s: float = 1.0,
) -> list[TuneResult]:
    """Tune every tuned row in turn, each with the same budget (n_trials and/or timeout per row)."""
    from orchestrator import tracking

    tune = targets(study, row=row)
    spec = tune[0].spec
    n = n_trials if n_trials is not None else spec.n_trials
    timeout = timeout_s if timeout_s is not None else (spec.timeout_minutes * 60 if spec.timeout_minutes else None)
    if n is None and timeout is None:
        raise UserError("give --n-trials or --timeout (the study's tune block sets neither)")
    slots = w.parse_devices(devices, workers=workers)
    kwargs: dict[str, Any] = {} if grace_s is None else {"grace_s": grace_s}
    qs = open_storage(storage, study=study.name, queue_dir=queue_dir, purpose="tune", **kwargs)
    warn_old_queue(qs)
    repair.repair_study(study, grace_s=qs.grace_s)  # what dead processes left in the tracking store
    if spec.second_objective is not None and spec.pruner != "none":
        log.warning("pruning is off: Optuna cannot prune a two-objective search (%s, %s)",
                    spec.objective, spec.second_objective)
    results = []
    for target in tune:
        results.append(_tune_one(target, qs=qs, storage=storage, queue_dir=queue_dir, n_trials=n, timeout=timeout,
                                 slots=slots, checkpoints=checkpoints, run_fn=run_fn, grace_s=grace_s,
                                 on_update=on_update, poll_s=poll_s, tracking_uri=tracking.tracking_uri()))
    return results


def _tune_one(target: Target, *, qs: QueueStorage, storage: str | None, queue_dir: Path | None,
              n_trials: int | None, timeout: float | None, slots: list[str], checkpoints: Path | None,
              run_fn: w.RunFn | None, grace_s: int | None, on_update: Callable[[TuneSnapshot], None] | None,
              poll_s: float, tracking_uri: str) -> TuneResult:
    from orchestrator import tracking

    t0 = time.time()
    study = open_study(target, qs, n_trials=n_trials)
    dists = distributions(target.spec.space)
    if not study.get_trials(deepcopy=False):
        defaults = default_params(target.base, space=dists)
        if defaults is not None:
            study.enqueue_trial(params=defaults, user_attrs={A_DEFAULT: True})
    parent = _parent_run(study, target=target, qs=qs, n_trials=n_trials)
    threads = w.cpu_threads(len(slots))
    specs = [TuneWorkerSpec(index=i, device=d, threads=threads, study_path=str(target.study.path), row=target.row,
                            storage_url=storage, queue_dir=str(queue_dir) if queue_dir else None,
                            parent_run_id=parent, checkpoints=str(checkpoints or TUNE_CHECKPOINTS), n_trials=n_trials,
                            deadline=t0 + timeout if timeout else None, run_fn=run_fn or w.default_run_fn,
                            tracking_uri=tracking_uri, grace_s=grace_s,
                            overrides=json.dumps(target.study.overrides, sort_keys=True))
             for i, d in enumerate(slots)]
    status = "FINISHED"
    try:
        if len(specs) == 1 and specs[0].device == "cpu":
            _run_here(specs[0], study=study, target=target, n_trials=n_trials, on_update=on_update, poll_s=poll_s,
                      started=t0)
        else:
            _run_spawned(specs, study=study, target=target, n_trials=n_trials, on_update=on_update, poll_s=poll_s,
                         started=t0)
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        result = summarize(study, target=target, parent_run_id=parent, wall_s=time.time() - t0)
        with contextlib.suppress(Exception):
            _tag_best(result, target=target, study=study)
        try:  # Optuna's history and importance plots on the parent run; never the session's failure
            from orchestrator.tune.plots import log_search_plots  # pyplot: only where a session ends

            log_search_plots(study, objective=target.spec.objective, parent_run_id=parent)
        except Exception as err:
            log.warning("tune plots of %s not logged: %s", target.name, err)
        tracking.Tracker(run_id=parent).terminate(status=status, error="interrupted" if status == "KILLED" else None)
    return result


def _run_here(spec: TuneWorkerSpec, *, study: optuna.Study, target: Target, n_trials: int | None,
              on_update: Callable[[TuneSnapshot], None] | None, poll_s: float, started: float) -> None:
    """One CPU worker in this process (no spawn cost); the view refreshes from a thread."""
    stop = threading.Event()

    def view() -> None:
        while not stop.wait(poll_s):
            with contextlib.suppress(Exception):
                on_update(snapshot(study, target=target, n_trials=n_trials, started=started))  # type: ignore[misc]

    thread = threading.Thread(target=view, daemon=True, name="tune-view") if on_update else None
    if thread:
        thread.start()
    try:
        work(spec)
    finally:
        stop.set()
        if thread:
            thread.join(timeout=5)
        if on_update:
            on_update(snapshot(study, target=target, n_trials=n_trials, started=started))


def _run_spawned(specs: Sequence[TuneWorkerSpec], *, study: optuna.Study, target: Target, n_trials: int | None,
                 on_update: Callable[[TuneSnapshot], None] | None, poll_s: float, started: float) -> None:
    procs = w.spawn(worker_main, [(s,) for s in specs], name="i2ploc-tune")

    def tick(alive: list[bool]) -> None:
        if on_update:
            with contextlib.suppress(Exception):
                on_update(snapshot(study, target=target, n_trials=n_trials, started=started))

    try:
        w.supervise(procs, tick=tick, poll_s=poll_s)  # Ctrl-C: the workers release their trials
    finally:
        for p in procs:
            p.join(timeout=w.JOIN_S)
        if on_update:
            on_update(snapshot(study, target=target, n_trials=n_trials, started=started))
    dead = [p.exitcode for p in procs if p.exitcode not in (0, None)]
    if dead:
        log.warning("%d tuning worker(s) exited with an error (exit codes %s); their trials are retried "
                    "by the next `i2ploc tune`", len(dead), dead)
