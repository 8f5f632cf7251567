"""One tuning worker: ask a trial, lease it, run it on every tuning seed with pruning, tell Optuna,
tag the MLflow runs; and the bookkeeping that keeps the budget exact under kill -9 (the stale
sweep, released / duplicate / surplus trials). Leases and heartbeats are orchestrator.workers'."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import platform
import time
import uuid
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna
from optuna.exceptions import UpdateFinishedTrialError
from optuna.trial import FrozenTrial, Trial, TrialState

from orchestrator import optuna_access as oa
from orchestrator import repair
from orchestrator import tags as T
from orchestrator import workers as w
from orchestrator.config import HASH_PATTERN
from orchestrator.errors import ConfigError, StopRun
from orchestrator.stop import Preempted
from orchestrator.storage import QueueStorage, open_storage
from orchestrator.tune.objective import objective_values
from orchestrator.tune.space import (
    VAL_QUERIES_ATTR,
    Target,
    distributions,
    make_sampler,
    open_study,
    slug,
    targets,
    trial_config,
    worker_seed,
)
from orchestrator.workers import A_OUTCOME, A_PID, A_WORKER, RELEASED

log = logging.getLogger(__name__)

PARENT_ATTR = "mlflow_parent_run_id"  # Optuna study user attr: the parent run shared by every session
# Trial user attrs (the lease keys A_HOST, A_PID, A_WORKER, A_BEAT and A_OUTCOME are the workers').
A_KEY, A_RETRY_OF, A_ERROR, A_RUN_IDS, A_EPOCH, A_EPOCHS_RUN, A_DEFAULT = (
    "trial_key", "retry_of", "error", "run_ids", "epoch", "epochs_run", "default")
# Outcomes that are real results (counted in the budget) ...
COMPLETE, PRUNED, FAIL = "COMPLETE", "PRUNED", "FAIL"
# ... and bookkeeping failures that are not (their place is taken by another trial); RELEASED is the workers'.
DUPLICATE, SURPLUS = "duplicate", "surplus"
MLFLOW_STATUS = {COMPLETE: "FINISHED", PRUNED: "KILLED", FAIL: "FAILED"}
TUNE_CHECKPOINTS = w.CHECKPOINTS  # <checkpoints>/<study>/tune/<row>/<trial key>/seed<k>
# A trial key names a checkpoint folder: the same shape as a config hash, checked when read back.
TRIAL_KEY_PATTERN = HASH_PATTERN
__all__ = ["A_OUTCOME", "A_PID", "A_WORKER", "RELEASED", "TuneWorkerSpec", "run_trial", "work", "worker_main"]


# --------------------------------------------------------------------------- counting
def counted(t: FrozenTrial) -> bool:
    """Does the trial take one place of the budget? (Every logical trial exactly once.)"""
    if t.state in (TrialState.WAITING, TrialState.RUNNING, TrialState.COMPLETE, TrialState.PRUNED):
        return True
    # FAIL: only real failures; released / duplicate / surplus ones and trials failed by the
    # native heartbeat (no outcome: their worker died) are replaced by a retry or by nothing.
    return t.state == TrialState.FAIL and t.user_attrs.get(A_OUTCOME) == FAIL


def epochs_run(t: FrozenTrial) -> int:
    """Training epochs the trial executed (recorded at its end; else one intermediate value per epoch)."""
    return int(t.user_attrs.get(A_EPOCHS_RUN, len(t.intermediate_values)))


def budget_used(trials: Sequence[FrozenTrial]) -> int:
    return sum(counted(t) for t in trials)


def excluded_reason(trial: FrozenTrial, trials: Sequence[FrozenTrial], *, n_trials: int | None) -> str | None:
    """DUPLICATE / SURPLUS when a just-asked trial must not run, else None."""
    retry_of = trial.user_attrs.get(A_RETRY_OF)
    if retry_of is not None and any(
        t.number < trial.number and t.user_attrs.get(A_RETRY_OF) == retry_of and counted(t) for t in trials
    ):
        return DUPLICATE
    if n_trials is not None and sum(counted(t) for t in trials if t.number < trial.number) >= n_trials:
        return SURPLUS
    return None


def best_trial(trials: Sequence[FrozenTrial], *, direction: str) -> FrozenTrial | None:
    """The COMPLETE trial with the best first objective (earliest on ties)."""
    done = [t for t in trials if t.state == TrialState.COMPLETE and t.values]
    if not done:
        return None
    sign = -1.0 if direction == "maximize" else 1.0
    return min(done, key=lambda t: (sign * t.values[0], t.number))


# --------------------------------------------------------------------------- the stale sweep
def sweep(study: optuna.Study, *, qs: QueueStorage, host: str) -> list[int]:
    """Fail the trials of dead workers and enqueue one copy of each; returns the released numbers."""
    for t in w.release_stale(study, host=host, grace_s=qs.grace_s):
        log.warning("trial %d of %s: worker %s is gone; the trial is retried", t.number, study.study_name,
                    t.user_attrs.get(A_WORKER, "?"))
    trials = study.get_trials(deepcopy=False)
    retried = {t.user_attrs.get(A_RETRY_OF) for t in trials if t.user_attrs.get(A_OUTCOME) != DUPLICATE}
    released = []
    for t in trials:
        if t.state != TrialState.FAIL or t.user_attrs.get(A_OUTCOME) not in (None, RELEASED) or t.number in retried:
            continue
        attrs: dict[str, Any] = {A_RETRY_OF: t.number}
        if A_KEY in t.user_attrs and t.params:  # same parameters: resume from its checkpoint
            attrs[A_KEY] = t.user_attrs[A_KEY]
        if t.user_attrs.get(A_DEFAULT):
            attrs[A_DEFAULT] = True
        study.enqueue_trial(params=dict(t.params), user_attrs=attrs)
        released.append(t.number)
    return released


# --------------------------------------------------------------------------- one worker
@dataclass(frozen=True, kw_only=True)
class TuneWorkerSpec(w.WorkerSpec):
    """A tuning worker: the shared worker settings plus the tuned row and its budget."""

    study_path: str
    row: str
    n_trials: int | None
    deadline: float | None  # epoch seconds; no new trial after it
    overrides: str = "{}"  # the session's --set (JSON), applied to the study file as the launcher did


def _open(spec: TuneWorkerSpec) -> tuple[Target, QueueStorage]:
    from orchestrator.study import load_study, with_overrides

    study = with_overrides(load_study(spec.study_path), json.loads(spec.overrides))
    target = targets(study, row=spec.row)[0]
    return target, open_storage(spec.storage_url, study=study.name, purpose="tune", **spec.storage_kwargs())


def worker_main(spec: TuneWorkerSpec) -> int:
    """A spawned worker process: bind the device, then run trials. Returns the number of trials run."""
    run_fn = w.prepare_process(spec)
    try:
        return work(spec, run_fn=run_fn)
    except (KeyboardInterrupt, Preempted):
        return 0


def work(spec: TuneWorkerSpec, *, run_fn: Callable[..., Any] | None = None) -> int:
    """Ask, run, tell until the budget is used up (or the deadline passed); returns trials run.

    Runs in a spawned worker (worker_main) or, for one CPU worker, in the launching process itself.
    """
    target, qs = _open(spec)
    host = platform.node()
    worker = w.worker_name(spec.index, host=host)
    probe = open_study(target, qs, n_trials=spec.n_trials)
    seed = worker_seed(sampler_seed=target.spec.sampler_seed, worker=f"w{spec.index}",
                       existing=len(probe.get_trials(deepcopy=False)))
    study = open_study(target, qs, sampler=make_sampler(target.spec, seed=seed, n_trials=spec.n_trials),
                       n_trials=spec.n_trials)
    run_fn = run_fn or spec.run_fn
    dists = distributions(target.spec.space)
    ran = 0
    while not w.stop_requested():
        if spec.deadline is not None and time.time() > spec.deadline:
            break
        sweep(study, qs=qs, host=host)
        trials = study.get_trials(deepcopy=False)
        waiting = any(t.state == TrialState.WAITING for t in trials)
        if not waiting and spec.n_trials is not None and budget_used(trials) >= spec.n_trials:
            # Budget handed out: stay while others run, so that a dead worker's trial is retried here.
            if any(t.state == TrialState.RUNNING and not w.is_stale(t, host=host, grace_s=qs.grace_s) for t in trials):
                time.sleep(spec.poll_s)
                continue
            break
        with warnings.catch_warnings():
            # We keep the heartbeat ourselves (below), which Optuna only expects inside optimize().
            warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used")
            trial = study.ask(fixed_distributions=dists)
        if A_KEY not in trial.user_attrs:  # a retry carries its dead predecessor's key (and checkpoints)
            oa.storage_of(study).set_trial_user_attr(oa.trial_id(trial), A_KEY, uuid.uuid4().hex[:12])
        w.lease(oa.storage_of(study), oa.trial_id(trial), worker=worker, host=host, native=qs.heartbeat_s is not None)
        key = str(oa.storage_of(study).get_trial_user_attrs(oa.trial_id(trial)).get(A_KEY))
        if not TRIAL_KEY_PATTERN.fullmatch(key):  # it names a folder that is deleted later: never a path
            _finish(study, trial, state=TrialState.FAIL,
                    attrs={A_OUTCOME: FAIL, A_ERROR: f"trial key from the storage is not 12 hex digits, got {key!r}"})
            continue
        reason = excluded_reason(oa.storage_of(study).get_trial(oa.trial_id(trial)), study.get_trials(deepcopy=False),
                                 n_trials=spec.n_trials)
        if reason is not None:
            _finish(study, trial, state=TrialState.FAIL, attrs={A_OUTCOME: reason})
            continue
        run_trial(study, trial, target=target, qs=qs, spec=spec, run_fn=run_fn)
        ran += 1
    return ran


def _finish(study: optuna.Study, trial: Trial, *, state: TrialState, attrs: Mapping[str, Any],
            values: Sequence[float] | None = None) -> bool:
    """Record attrs, then the state (attrs first: a finished trial takes no attrs). False if already finished."""
    try:
        w.set_attrs(oa.storage_of(study), oa.trial_id(trial), dict(attrs))
        if state == TrialState.COMPLETE:
            study.tell(trial, values=list(values or []))
        elif state == TrialState.PRUNED:
            study.tell(trial, state=TrialState.PRUNED)
        else:
            study.tell(trial, state=TrialState.FAIL)
        return True
    except (UpdateFinishedTrialError, ValueError, RuntimeError) as err:
        log.warning("trial %d was finished elsewhere (released as stale?): %s", trial.number, err)
        return False


def run_trial(study: optuna.Study, trial: Trial, *, target: Target, qs: QueueStorage, spec: TuneWorkerSpec,
              run_fn: Callable[..., Any]) -> str:
    """Train the trial on every tuning seed; tell Optuna; tag the MLflow runs. Returns the outcome."""
    from orchestrator import tracking

    tune = target.spec
    params = dict(trial.params)
    key = str(oa.storage_of(study).get_trial_user_attrs(oa.trial_id(trial))[A_KEY])  # checked by work()
    reported: set[int] = set()
    pruned = {"flag": False}
    pruning = not isinstance(study.pruner, optuna.pruners.NopPruner)
    multi = tune.second_objective is not None
    values: list[list[float]] = []
    run_ids: list[str] = []
    outcome_state, error = COMPLETE, None
    base_tags = {T.KIND: T.TRIAL_KIND, T.STUDY: target.study.name, T.ROW: target.row, T.TUNE_STUDY: target.name,
                 T.TRIAL_KEY: key, **{f"{T.PARAM_PREFIX}{k}": str(v) for k, v in params.items()}}
    def release(stop: BaseException) -> None:
        # Interrupted, not failed: the next session (or a live worker) retries it from its checkpoint.
        _finish(study, trial, state=TrialState.FAIL, attrs={A_OUTCOME: RELEASED})

    with w.leased(oa.storage_of(study), oa.trial_id(trial), every=spec.heartbeat_s,
                  native=qs.heartbeat_s is not None, on_stop=release):
        for si, seed in enumerate(tune.seeds):
            try:
                cfg = trial_config(target.base, params=params, seed=seed, source=f"{target.name} trial {trial.number}")
            except ConfigError as err:  # e.g. a sampled combination the config rejects
                outcome_state, error = FAIL, str(err)
                break
            offset = si * target.epochs

            def on_epoch(epoch: int, metrics: Mapping[str, float], offset: int = offset) -> None:
                value = metrics.get(tune.objective)
                if epoch == 0 or value is None or not math.isfinite(value):
                    return  # epoch 0 is the untrained model: it says nothing about the parameters
                step = offset + epoch
                if step not in reported:  # a resumed run repeats no epoch, a restarted one may
                    if not multi:  # Optuna takes no intermediate values in a multi-objective study
                        trial.report(float(value), step)
                    reported.add(step)
                with contextlib.suppress(Exception):
                    oa.storage_of(study).set_trial_user_attr(oa.trial_id(trial), A_EPOCH, step)
                    if metrics.get("val/queries"):  # the unit of the pruner's noise floor (through the
                        # trial, so that the trial should_prune reads carries it)
                        trial.set_user_attr(VAL_QUERIES_ATTR, int(metrics["val/queries"]))
                if pruning and trial.should_prune():
                    pruned["flag"] = True
                    raise StopRun(status="KILLED", reason=f"pruned by {tune.pruner} at epoch {epoch}")

            tags = {**base_tags, T.TRIAL: str(trial.number), T.SEED: str(seed)}
            run_dir = Path(spec.checkpoints) / target.study.name / "tune" / slug(target.row) / key / f"seed{seed}"
            try:
                out = run_fn(cfg, run_dir=run_dir, experiment=target.study.name,
                             run_name=f"trial {trial.number} {target.row} seed={seed}", tags=tags,
                             parent_run_id=spec.parent_run_id, epoch_callback=on_epoch, quiet=True)
            except Exception as err:  # a bug in the run function: the search goes on
                log.exception("trial %d raised", trial.number)
                outcome_state, error = FAIL, f"{type(err).__name__}: {err}"
                break
            run_ids.append(out.run_id)
            repair.close_trial_orphans(experiment=target.study.name, key=key, seed=seed, keep=out.run_id,
                           number=trial.number)
            if pruned["flag"]:
                outcome_state = PRUNED
                break
            if out.status != "FINISHED":
                outcome_state, error = FAIL, out.error or f"run ended {out.status}"
                break
            metrics = {**out.metrics, "run/duration_s": float(out.duration_s)}
            names = [tune.objective] + ([tune.second_objective] if tune.second_objective else [])
            missing = [n for n in names if n not in metrics or not math.isfinite(float(metrics[n]))]
            if missing:
                outcome_state = FAIL
                error = f"metric {missing[0]!r} missing or not finite (have {', '.join(sorted(metrics))})"
                tracking.Tracker(run_id=out.run_id).terminate(status="FAILED", error=error)
                break
            values.append(objective_values(out.run_id, names=names, directions=target.directions, metrics=metrics))

    state = {COMPLETE: TrialState.COMPLETE, PRUNED: TrialState.PRUNED, FAIL: TrialState.FAIL}[outcome_state]
    mean = [math.fsum(v[i] for v in values) / len(values) for i in range(len(values[0]))] if values else None
    _finish(study, trial, state=state, values=mean,
            attrs={A_OUTCOME: outcome_state, A_ERROR: error, A_RUN_IDS: ",".join(run_ids),
                   A_EPOCHS_RUN: len(reported)})
    log.info("%s trial %d %s%s (%s)", target.name, trial.number, outcome_state,
             f" {mean[0]:.4f}" if mean else (f": {error}" if error else f" after {len(reported)} epochs"),
             ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()))
    for rid in run_ids:  # resumed runs were created with the dead trial's tags: write the final ones
        tracking.Tracker(run_id=rid).set_tags({**base_tags, T.TRIAL: str(trial.number), T.TRIAL_STATE: outcome_state,
                                               T.KIND: T.TRIAL_KIND})
    if outcome_state != FAIL:  # a finished trial is never resumed: its checkpoints only take space
        import shutil

        shutil.rmtree(Path(spec.checkpoints) / target.study.name / "tune" / slug(target.row) / key,
                      ignore_errors=True)
    return outcome_state
