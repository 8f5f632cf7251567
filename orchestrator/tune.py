"""Hyperparameter search over a study's `tune` block: Optuna, pruned, resumable, spread over workers.

One Optuna study per tuned row (`tune:<study>:<row>`), in the same storage as the study's work
queue (orchestrator.storage: a journal file under mlruns/ by default, PostgreSQL across machines).
Every trial is a training run (`execute_run`) of the row's config with the trial's parameters and
a tuning seed (never a reporting seed); its validation metric is reported after every epoch as an
intermediate value, and the pruner may stop it (StopRun -> MLflow status KILLED, trial PRUNED).

MLflow: experiment = study; one parent run per tuned row (kept across sessions: its id is a user
attr of the Optuna study, a resumed session reopens it); a child run per trial and tuning seed,
tagged with the trial number, its parameters and final state, its status matching
(COMPLETE -> FINISHED, PRUNED -> KILLED, FAIL -> FAILED). The best trial is tagged on the parent.

Resume and dead workers. `i2ploc tune NAME` again continues the same Optuna study: finished trials
are kept and count towards the budget. A RUNNING trial whose worker is gone (same host: its pid is
dead, e.g. after kill -9; PostgreSQL: Optuna's native heartbeat went stale; journal on another
host: our lease heartbeat is older than the grace period) is failed with outcome `released` and a
copy with the same parameters and the same trial key is enqueued; the copy resumes from the dead
trial's checkpoint inside the same MLflow run. Released copies, duplicates (two workers released
the same trial at once) and surplus trials (two workers asked for the last slot at once) are
failed with an outcome that excludes them from the budget, so no trial is counted twice.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
import platform
import re
import threading
import time
import uuid
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.distributions import BaseDistribution, CategoricalDistribution, FloatDistribution, IntDistribution
from optuna.exceptions import UpdateFinishedTrialError
from optuna.trial import FrozenTrial, Trial, TrialState

from orchestrator import queue as q
from orchestrator.config import RunConfig, set_dotted, validate_tree
from orchestrator.errors import ConfigError, StopRun, UserError
from orchestrator.storage import QueueStorage, default_journal_path, fail_stale_native, open_storage
from orchestrator.study import SEED_KEY, ParamSpec, Study, TuneSpec

log = logging.getLogger(__name__)

TUNE_KIND, TRIAL_KIND = "tune", "tune-trial"  # values of the i2ploc.kind tag
TAG_KIND, TAG_TRIAL, TAG_STATE, TAG_KEY, TAG_TUNE = (
    "i2ploc.kind", "i2ploc.trial", "i2ploc.trial_state", "i2ploc.trial_key", "i2ploc.tune_study")
PARAM_TAG_PREFIX = "param."  # child runs: one tag per tuned parameter (the config params hold them too)
BEST_TAG_PREFIX = "best."  # parent run: best.<param>, best.trial, best.value, best.run_id
PARENT_ATTR = "mlflow_parent_run_id"  # Optuna study user attr: the parent run shared by every session

# Trial user attrs.
A_KEY, A_RETRY_OF, A_OUTCOME, A_ERROR, A_RUN_IDS, A_EPOCH, A_EPOCHS_RUN, A_DEFAULT = (
    "trial_key", "retry_of", "outcome", "error", "run_ids", "epoch", "epochs_run", "default")
A_HOST, A_PID, A_WORKER, A_BEAT = q.A_HOST, q.A_PID, q.A_WORKER, q.A_BEAT
# Outcomes that are real results (counted in the budget) ...
COMPLETE, PRUNED, FAIL = "COMPLETE", "PRUNED", "FAIL"
# ... and bookkeeping failures that are not (their place is taken by another trial).
RELEASED, DUPLICATE, SURPLUS = "released", "duplicate", "surplus"
MLFLOW_STATUS = {COMPLETE: "FINISHED", PRUNED: "KILLED", FAIL: "FAILED"}

TUNE_CHECKPOINTS = q.CHECKPOINTS  # <checkpoints>/<study>/tune/<row>/<trial key>/seed<k>


def tune_study_name(study: str, row: str) -> str:
    return f"tune:{study}:{row}"


# --------------------------------------------------------------------------- pure parts
def distributions(space: Mapping[str, ParamSpec]) -> dict[str, BaseDistribution]:
    """The study file's search space as Optuna distributions (suggested all at once at ask time)."""
    out: dict[str, BaseDistribution] = {}
    for key, p in space.items():
        if p.kind == "categorical":
            out[key] = CategoricalDistribution(list(p.choices or []))
        elif p.kind == "int":
            out[key] = IntDistribution(int(p.low), int(p.high), log=p.log, step=int(p.step or 1))  # type: ignore[arg-type]
        else:
            out[key] = FloatDistribution(float(p.low), float(p.high), log=p.log, step=p.step)  # type: ignore[arg-type]
    return out


def trial_config(base: RunConfig, *, params: Mapping[str, Any], seed: int, source: str = "tune") -> RunConfig:
    """The row's resolved config with the trial's parameters and a tuning seed on top."""
    tree = base.model_dump(mode="json")
    for key, value in {**params, SEED_KEY: seed}.items():
        set_dotted(tree, key, value, source=source)
    return validate_tree(tree, source=source)


def default_params(base: RunConfig, *, space: Mapping[str, BaseDistribution]) -> dict[str, Any] | None:
    """The row's own values of the tuned keys, when every one lies inside the search space.

    Enqueued as the first trial, so the study measures the defaults under the same budget and the
    closing comparison (best vs default) needs no extra run.
    """
    flat: dict[str, Any] = {}

    def walk(prefix: str, node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(f"{prefix}.{k}" if prefix else k, v)
        else:
            flat[prefix] = node

    walk("", base.model_dump(mode="json"))
    out = {}
    for key, dist in space.items():
        value = flat.get(key)
        if isinstance(dist, CategoricalDistribution):
            inside = value in dist.choices
        else:
            inside = isinstance(value, int | float) and dist.low <= value <= dist.high  # type: ignore[attr-defined]
        if value is None or not inside:
            return None
        out[key] = value
    return out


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


def make_sampler(spec: TuneSpec, *, seed: int, n_trials: int | None) -> optuna.samplers.BaseSampler:
    if spec.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    # TPE's default of 10 random start-up trials would leave nothing for TPE in a small budget.
    startup = 10 if n_trials is None else max(1, min(10, n_trials // 3))
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=startup)


def make_pruner(spec: TuneSpec, *, steps: int, n_trials: int | None) -> optuna.pruners.BasePruner:
    """`steps` = training epochs x tuning seeds (the intermediate values of one full trial)."""
    if spec.second_objective is not None or spec.pruner == "none":
        return optuna.pruners.NopPruner()  # Optuna cannot prune multi-objective trials
    if spec.pruner == "median":
        # Compare once a few trials have finished: a quarter of the budget, between 1 and 5.
        startup = 5 if n_trials is None else max(1, min(5, n_trials // 4))
        return optuna.pruners.MedianPruner(n_startup_trials=startup, n_warmup_steps=1)
    if spec.pruner == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=1, reduction_factor=3)
    return optuna.pruners.HyperbandPruner(min_resource=1, max_resource=max(1, steps), reduction_factor=3)


def worker_seed(*, sampler_seed: int, worker: str, existing: int) -> int:
    """A sampler seed per worker and session: reproducible for one worker from scratch, but two
    workers (or a resumed session) do not replay the same random start-up points."""
    blob = f"{sampler_seed}:{worker}:{existing}".encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:4], "big")


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "row"


# --------------------------------------------------------------------------- targets
@dataclass(frozen=True)
class Target:
    """One tuned row of a study."""

    study: Study
    row: str
    spec: TuneSpec
    base: RunConfig  # the row's resolved config (its first reporting seed; the seed is replaced)

    @property
    def name(self) -> str:
        return tune_study_name(self.study.name, self.row)

    @property
    def epochs(self) -> int:
        return self.base.train.epochs

    @property
    def steps(self) -> int:
        return self.epochs * len(self.spec.seeds)

    @property
    def directions(self) -> list[str]:
        d = [self.spec.direction]
        return d + [self.spec.second_direction] if self.spec.second_objective else d


def targets(study: Study, *, row: str | None = None) -> list[Target]:
    """The rows to tune (the block's `rows`, else every row), checked up front."""
    spec = study.spec.tune
    src = str(study.path)
    if spec is None:
        raise ConfigError(f"{src}: no 'tune' block (add tune: {{objective, n_trials, space: ...}})")
    if not spec.objective.startswith("val/"):
        raise ConfigError(f"{src}: tune.objective: select on a validation metric (val/...), got {spec.objective!r}")
    overlap = sorted(set(spec.seeds) & set(study.spec.seeds))
    if overlap:
        raise ConfigError(f"{src}: tune.seeds: {overlap} are also reporting seeds; tuning seeds must differ "
                          "(a row tuned on its reporting seeds reports an optimistic number)")
    rows = list(spec.rows) if spec.rows else list(study.rows)
    for r in rows:
        if r not in study.rows:
            raise ConfigError(f"{src}: tune.rows: no row named {r!r} (rows: {', '.join(study.rows)})")
    if row is not None:
        if row not in rows:
            raise UserError(f"--row {row!r}: not a tuned row of {study.name} (tuned: {', '.join(rows)})")
        rows = [row]
    return [Target(study=study, row=r, spec=spec, base=study.runs_of(r)[0].config) for r in rows]


def open_study(target: Target, qs: QueueStorage, *, sampler: optuna.samplers.BaseSampler | None = None,
               n_trials: int | None = None) -> optuna.Study:
    try:
        return optuna.create_study(
            study_name=target.name, storage=qs.storage, load_if_exists=True, directions=target.directions,
            sampler=sampler, pruner=make_pruner(target.spec, steps=target.steps, n_trials=n_trials),
        )
    except ValueError as err:  # e.g. the directions changed since the study was created
        raise UserError(f"Optuna study {target.name!r} in {qs.url}: {err}") from None
    except Exception as err:  # an unreachable server surfaces here on first use
        if isinstance(err, UserError):
            raise
        raise UserError(f"storage {qs.url}: {str(err).splitlines()[0]}") from None


# --------------------------------------------------------------------------- leases and retries
def sweep(study: optuna.Study, *, qs: QueueStorage, host: str) -> list[int]:
    """Fail the trials of dead workers and enqueue one copy of each; returns the released numbers."""
    storage = study._storage
    fail_stale_native(study)  # PostgreSQL: Optuna's heartbeat check (a no-op on a journal file)
    trials = study.get_trials(deepcopy=False)
    for t in trials:
        if t.state == TrialState.RUNNING and q.is_stale(t, host=host, grace_s=qs.grace_s):
            try:
                storage.set_trial_user_attr(t._trial_id, A_OUTCOME, RELEASED)
                storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL)
            except UpdateFinishedTrialError:
                continue  # its worker finished it, or another process released it first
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


# --------------------------------------------------------------------------- one worker
@dataclass(frozen=True)
class WorkerSpec:
    """What a tuning worker needs (picklable: extra workers start with the spawn method)."""

    index: int
    device: str
    threads: int
    study_path: str
    row: str
    storage_url: str | None
    queue_dir: str | None
    parent_run_id: str
    checkpoints: str
    n_trials: int | None
    deadline: float | None  # epoch seconds; no new trial after it
    run_fn: str = q.DEFAULT_RUN_FN
    tracking_uri: str | None = None
    poll_s: float = 1.0
    heartbeat_s: float = 5.0
    grace_s: int | None = None


def _open(spec: WorkerSpec) -> tuple[Target, QueueStorage]:
    from orchestrator.study import load_study

    study = load_study(spec.study_path)
    target = targets(study, row=spec.row)[0]
    kwargs: dict[str, Any] = {} if spec.grace_s is None else {"grace_s": spec.grace_s}
    qs = open_storage(spec.storage_url, study=study.name,
                      queue_dir=Path(spec.queue_dir) if spec.queue_dir else None, **kwargs)
    return target, qs


def worker_main(spec: WorkerSpec) -> int:
    """A spawned worker process: bind the device, then run trials. Returns the number of trials run."""
    os.environ["CUDA_VISIBLE_DEVICES"] = "" if spec.device == "cpu" else spec.device
    os.environ["OMP_NUM_THREADS"] = str(spec.threads)
    if spec.tracking_uri:
        os.environ["MLFLOW_TRACKING_URI"] = spec.tracking_uri
    import signal

    signal.signal(signal.SIGTERM, q.raise_interrupt)
    import torch  # noqa: PLC0415  (after CUDA_VISIBLE_DEVICES)

    torch.set_num_threads(spec.threads)
    try:
        return work(spec)
    except KeyboardInterrupt:
        return 0


def work(spec: WorkerSpec) -> int:
    """Ask, run, tell until the budget is used up (or the deadline passed); returns trials run."""
    target, qs = _open(spec)
    host = platform.node()
    worker = f"{host}:{os.getpid()}/w{spec.index}"
    probe = open_study(target, qs, n_trials=spec.n_trials)
    seed = worker_seed(sampler_seed=target.spec.sampler_seed, worker=f"w{spec.index}",
                       existing=len(probe.get_trials(deepcopy=False)))
    study = open_study(target, qs, sampler=make_sampler(target.spec, seed=seed, n_trials=spec.n_trials),
                       n_trials=spec.n_trials)
    run_fn = q.load_run_fn(spec.run_fn)
    dists = distributions(target.spec.space)
    ran = 0
    while True:
        if spec.deadline is not None and time.time() > spec.deadline:
            break
        sweep(study, qs=qs, host=host)
        trials = study.get_trials(deepcopy=False)
        waiting = any(t.state == TrialState.WAITING for t in trials)
        if not waiting and spec.n_trials is not None and budget_used(trials) >= spec.n_trials:
            # Budget handed out: stay while others run, so that a dead worker's trial is retried here.
            if any(t.state == TrialState.RUNNING and not q.is_stale(t, host=host, grace_s=qs.grace_s) for t in trials):
                time.sleep(spec.poll_s)
                continue
            break
        with warnings.catch_warnings():
            # We keep the heartbeat ourselves (below), which Optuna only expects inside optimize().
            warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used")
            trial = study.ask(fixed_distributions=dists)
        _lease(study, trial, worker=worker, host=host, native=qs.heartbeat_s is not None)
        reason = excluded_reason(study._storage.get_trial(trial._trial_id), study.get_trials(deepcopy=False),
                                 n_trials=spec.n_trials)
        if reason is not None:
            _finish(study, trial, state=TrialState.FAIL, attrs={A_OUTCOME: reason})
            continue
        run_trial(study, trial, target=target, qs=qs, spec=spec, run_fn=run_fn)
        ran += 1
    return ran


def _lease(study: optuna.Study, trial: Trial, *, worker: str, host: str, native: bool) -> None:
    storage = study._storage
    if A_KEY not in trial.user_attrs:
        storage.set_trial_user_attr(trial._trial_id, A_KEY, uuid.uuid4().hex[:12])
    # pid last: its presence is what makes other processes judge the lease
    for key, value in ((A_BEAT, time.time()), (A_HOST, host), (A_WORKER, worker), (A_PID, os.getpid())):
        storage.set_trial_user_attr(trial._trial_id, key, value)
    if native:
        storage.record_heartbeat(trial._trial_id)  # RDB: Optuna's own heartbeat (a journal has none)


@contextlib.contextmanager
def _heartbeat(study: optuna.Study, trial: Trial, *, every: float, native: bool) -> Iterator[None]:
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(every):
            try:
                study._storage.set_trial_user_attr(trial._trial_id, A_BEAT, time.time())
                if native:
                    study._storage.record_heartbeat(trial._trial_id)
            except UpdateFinishedTrialError:
                return
            except Exception:  # a storage hiccup must not kill the run; the next beat retries
                log.debug("heartbeat failed", exc_info=True)

    thread = threading.Thread(target=beat, daemon=True, name=f"tune-heartbeat-{trial.number}")
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=5)


def _finish(study: optuna.Study, trial: Trial, *, state: TrialState, attrs: Mapping[str, Any],
            values: Sequence[float] | None = None) -> bool:
    """Record attrs, then the state (attrs first: a finished trial takes no attrs). False if already finished."""
    try:
        for k, v in attrs.items():
            if v is not None:
                study._storage.set_trial_user_attr(trial._trial_id, k, v[:2000] if isinstance(v, str) else v)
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


def run_trial(study: optuna.Study, trial: Trial, *, target: Target, qs: QueueStorage, spec: WorkerSpec,
              run_fn: Callable[..., Any]) -> str:
    """Train the trial on every tuning seed; tell Optuna; tag the MLflow runs. Returns the outcome."""
    from orchestrator import tracking

    tune = target.spec
    params = dict(trial.params)
    key = str(study._storage.get_trial_user_attrs(trial._trial_id)[A_KEY])
    reported: set[int] = set()
    pruned = {"flag": False}
    pruning = not isinstance(study.pruner, optuna.pruners.NopPruner)
    multi = tune.second_objective is not None
    values: list[list[float]] = []
    run_ids: list[str] = []
    outcome_state, error = COMPLETE, None
    base_tags = {TAG_KIND: TRIAL_KIND, q.TAG_STUDY: target.study.name, q.TAG_ROW: target.row, TAG_TUNE: target.name,
                 TAG_KEY: key, **{f"{PARAM_TAG_PREFIX}{k}": str(v) for k, v in params.items()}}
    with _heartbeat(study, trial, every=spec.heartbeat_s, native=qs.heartbeat_s is not None):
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
                    study._storage.set_trial_user_attr(trial._trial_id, A_EPOCH, step)
                if pruning and trial.should_prune():
                    pruned["flag"] = True
                    raise StopRun(status="KILLED", reason=f"pruned by {tune.pruner} at epoch {epoch}")

            tags = {**base_tags, TAG_TRIAL: str(trial.number), q.TAG_SEED: str(seed)}
            run_dir = Path(spec.checkpoints) / target.study.name / "tune" / slug(target.row) / key / f"seed{seed}"
            try:
                out = run_fn(cfg, run_dir=run_dir, experiment=target.study.name,
                             run_name=f"trial {trial.number} {target.row} seed={seed}", tags=tags,
                             parent_run_id=spec.parent_run_id, epoch_callback=on_epoch, quiet=True)
            except KeyboardInterrupt:
                # Interrupted, not failed: the next session retries it from its checkpoint.
                _finish(study, trial, state=TrialState.FAIL, attrs={A_OUTCOME: RELEASED})
                raise
            except Exception as err:  # a bug in the run function: the search goes on
                log.exception("trial %d raised", trial.number)
                outcome_state, error = FAIL, f"{type(err).__name__}: {err}"
                break
            run_ids.append(out.run_id)
            _close_orphans(tracking, experiment=target.study.name, key=key, seed=seed, keep=out.run_id,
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
            values.append([float(metrics[n]) for n in names])

    state = {COMPLETE: TrialState.COMPLETE, PRUNED: TrialState.PRUNED, FAIL: TrialState.FAIL}[outcome_state]
    mean = [math.fsum(v[i] for v in values) / len(values) for i in range(len(values[0]))] if values else None
    _finish(study, trial, state=state, values=mean,
            attrs={A_OUTCOME: outcome_state, A_ERROR: error, A_RUN_IDS: ",".join(run_ids),
                   A_EPOCHS_RUN: len(reported)})
    log.info("%s trial %d %s%s (%s)", target.name, trial.number, outcome_state,
             f" {mean[0]:.4f}" if mean else (f": {error}" if error else f" after {len(reported)} epochs"),
             ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()))
    for rid in run_ids:  # resumed runs were created with the dead trial's tags: write the final ones
        tracking.Tracker(run_id=rid).set_tags({**base_tags, TAG_TRIAL: str(trial.number), TAG_STATE: outcome_state,
                                               TAG_KIND: TRIAL_KIND})
    if outcome_state != FAIL:  # a finished trial is never resumed: its checkpoints only take space
        import shutil

        shutil.rmtree(Path(spec.checkpoints) / target.study.name / "tune" / slug(target.row) / key,
                      ignore_errors=True)
    return outcome_state


def _close_orphans(tracking: Any, *, experiment: str, key: str, seed: int, keep: str, number: int) -> None:
    """MLflow runs of this trial key and seed left RUNNING by a worker that died before its first
    checkpoint (the retry could not reopen them): they end FAILED, matching the released trial."""
    for r in tracking.find_runs(experiment=experiment, tags={TAG_KEY: key, q.TAG_SEED: str(seed)}):
        if r.run_id != keep and r.status == "RUNNING":
            tracking.Tracker(run_id=r.run_id).terminate(
                status="FAILED", error=f"worker died before its first checkpoint; retried as trial {number}")


# --------------------------------------------------------------------------- launcher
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


def snapshot(study: optuna.Study, *, target: Target, n_trials: int | None) -> TuneSnapshot:
    trials = study.get_trials(deepcopy=False)
    snap = TuneSnapshot(name=target.name, n_trials=n_trials, steps=target.steps, used=budget_used(trials))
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


def best_trial(trials: Sequence[FrozenTrial], *, direction: str) -> FrozenTrial | None:
    """The COMPLETE trial with the best first objective (earliest on ties)."""
    done = [t for t in trials if t.state == TrialState.COMPLETE and t.values]
    if not done:
        return None
    sign = -1.0 if direction == "maximize" else 1.0
    return min(done, key=lambda t: (sign * t.values[0], t.number))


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
    parent = tracking.start_run(experiment=target.study.name, run_name=f"tune {target.row}",
                                tags={TAG_KIND: TUNE_KIND, q.TAG_STUDY: target.study.name, q.TAG_ROW: target.row,
                                      TAG_TUNE: target.name, "i2ploc.storage": qs.kind,
                                      "i2ploc.host": platform.node()})
    study.set_user_attr(PARENT_ATTR, parent.run_id)
    tune = target.spec
    parent.log_params({
        "tune.objective": tune.objective, "tune.direction": tune.direction,
        "tune.second_objective": tune.second_objective or "", "tune.n_trials": n_trials if n_trials else "",
        "tune.sampler": tune.sampler, "tune.sampler_seed": tune.sampler_seed, "tune.pruner": tune.pruner,
        "tune.seeds": ",".join(map(str, tune.seeds)), "tune.epochs": target.epochs,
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
        tags = {f"{BEST_TAG_PREFIX}trial": str(result.best_number), f"{BEST_TAG_PREFIX}value": f"{result.best_value}",
                f"{BEST_TAG_PREFIX}run_id": str(best.user_attrs.get(A_RUN_IDS, "")),
                **{f"{BEST_TAG_PREFIX}{k}": str(v) for k, v in result.best_params.items()}}
    tracker.set_tags(tags)
    metrics = {"tune/complete": result.complete, "tune/pruned": result.pruned, "tune/failed": result.failed,
               "tune/epochs_run": result.epochs_run, "tune/epochs_saved": result.epochs_saved,
               "tune/wall_s": result.wall_s}
    if result.best_value is not None:
        metrics["tune/best_value"] = result.best_value
    if result.default_value is not None:
        metrics["tune/default_value"] = result.default_value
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
    run_fn: str | None = None,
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
    slots = q.parse_devices(devices, workers=workers)
    kwargs: dict[str, Any] = {} if grace_s is None else {"grace_s": grace_s}
    qs = open_storage(storage, study=study.name, queue_dir=queue_dir, **kwargs)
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
              run_fn: str | None, grace_s: int | None, on_update: Callable[[TuneSnapshot], None] | None,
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
    threads = q.cpu_threads(len(slots))
    specs = [WorkerSpec(index=i, device=d, threads=threads, study_path=str(target.study.path), row=target.row,
                        storage_url=storage, queue_dir=str(queue_dir) if queue_dir else None, parent_run_id=parent,
                        checkpoints=str(checkpoints or TUNE_CHECKPOINTS), n_trials=n_trials,
                        deadline=t0 + timeout if timeout else None, run_fn=run_fn or q.DEFAULT_RUN_FN,
                        tracking_uri=tracking_uri, grace_s=grace_s)
             for i, d in enumerate(slots)]
    status = "FINISHED"
    try:
        if len(specs) == 1 and specs[0].device == "cpu":
            _run_here(specs[0], study=study, target=target, n_trials=n_trials, on_update=on_update, poll_s=poll_s)
        else:
            _run_spawned(specs, study=study, target=target, n_trials=n_trials, on_update=on_update, poll_s=poll_s)
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        result = summarize(study, target=target, parent_run_id=parent, wall_s=time.time() - t0)
        with contextlib.suppress(Exception):
            _tag_best(result, target=target, study=study)
        tracking.Tracker(run_id=parent).terminate(status=status, error="interrupted" if status == "KILLED" else None)
    return result


def _run_here(spec: WorkerSpec, *, study: optuna.Study, target: Target, n_trials: int | None,
              on_update: Callable[[TuneSnapshot], None] | None, poll_s: float) -> None:
    """One CPU worker in this process (no spawn cost); the view refreshes from a thread."""
    stop = threading.Event()

    def view() -> None:
        while not stop.wait(poll_s):
            with contextlib.suppress(Exception):
                on_update(snapshot(study, target=target, n_trials=n_trials))  # type: ignore[misc]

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
            on_update(snapshot(study, target=target, n_trials=n_trials))


def _run_spawned(specs: Sequence[WorkerSpec], *, study: optuna.Study, target: Target, n_trials: int | None,
                 on_update: Callable[[TuneSnapshot], None] | None, poll_s: float) -> None:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # fork would copy open storage connections and torch threads
    procs = [ctx.Process(target=worker_main, args=(s,), name=f"i2ploc-tune-{s.index}") for s in specs]
    for p in procs:
        p.start()
    try:
        while any(p.is_alive() for p in procs):
            if on_update:
                with contextlib.suppress(Exception):
                    on_update(snapshot(study, target=target, n_trials=n_trials))
            time.sleep(poll_s)
    except KeyboardInterrupt:
        for p in procs:
            if p.is_alive():
                p.terminate()  # SIGTERM -> KeyboardInterrupt in the worker: its trial is released
        raise
    finally:
        for p in procs:
            p.join(timeout=30)
        if on_update:
            on_update(snapshot(study, target=target, n_trials=n_trials))
    dead = [p.exitcode for p in procs if p.exitcode not in (0, None)]
    if dead:
        log.warning("%d tuning worker(s) exited with an error (exit codes %s); their trials are retried "
                    "by the next `i2ploc tune`", len(dead), dead)


# --------------------------------------------------------------------------- best / write-row
@dataclass(frozen=True)
class Best:
    name: str
    row: str
    number: int
    value: float
    params: dict[str, Any]
    default_value: float | None
    trials: int


def best_params(study: Study, *, row: str | None = None, storage: str | None = None,
                queue_dir: Path | None = None) -> list[Best]:
    """The best COMPLETE trial of every tuned row (rows never tuned are reported as errors)."""
    out = []
    if storage is None and not default_journal_path(study.name, root=queue_dir).exists():
        # reading must not create the journal file
        raise UserError(f"no tuning storage {default_journal_path(study.name, root=queue_dir)}: "
                        f"run `i2ploc tune {study.name}` first (or pass --storage)")
    qs = open_storage(storage, study=study.name, queue_dir=queue_dir)
    for target in targets(study, row=row):
        try:
            ostudy = optuna.load_study(study_name=target.name, storage=qs.storage)
        except KeyError:
            raise UserError(f"{target.name!r} not in {qs.url}: run `i2ploc tune {study.name}` first") from None
        trials = ostudy.get_trials(deepcopy=False)
        best = best_trial(trials, direction=target.spec.direction)
        if best is None:
            raise UserError(f"{target.name!r}: no completed trial yet ({len(trials)} trials in {qs.url})")
        default = next((t for t in trials if t.user_attrs.get(A_DEFAULT) and t.state == TrialState.COMPLETE), None)
        out.append(Best(name=target.name, row=target.row, number=best.number, value=best.values[0],
                        params=dict(best.params), default_value=default.values[0] if default else None,
                        trials=budget_used(trials)))
    return out


def write_row(study: Study, *, row: str, best: Best) -> Path:
    """Add `row` (the tuned row's overrides + the best parameters) to the study file, keeping every
    other line of it (comments included); atomic; the result must load as a study."""
    import yaml

    from orchestrator.study import parse_study

    path = study.path
    spec_rows = study.spec.rows
    if spec_rows is None:
        raise UserError(f"{path}: has no 'rows' mapping (grid-only study); add the tuned values by hand")
    if row in spec_rows:
        raise UserError(f"{path}: row {row!r} exists already; choose another --write-row name")
    overrides = {**_flat(spec_rows.get(best.row, {})), **best.params}
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if re.match(r"^rows\s*:\s*(#.*)?$", ln)), None)
    if start is None:
        raise UserError(f"{path}: 'rows:' must be a block mapping (one row per line) for --write-row")
    end, indent = start + 1, None
    for i in range(start + 1, len(lines)):
        ln = lines[i]
        if not ln.strip() or ln.lstrip().startswith("#"):
            continue
        if not ln[0].isspace():
            break
        indent = indent if indent is not None else ln[: len(ln) - len(ln.lstrip())]
        end = i + 1
    indent = indent or "  "
    entry = yaml.safe_dump({row: overrides}, default_flow_style=True, width=10**6, sort_keys=False).strip()[1:-1]
    note = (f"{indent}# tuned: {best.name} trial {best.number}, {study.spec.tune.objective if study.spec.tune else ''}"
            f" {best.value:.4f} (i2ploc tune best {study.name} --write-row)\n")
    new = lines[:end] + ([] if lines[end - 1].endswith("\n") else ["\n"]) + [note, f"{indent}{entry}\n"] + lines[end:]
    new_text = "".join(new)
    parsed = parse_study(yaml.safe_load(new_text), path=path)  # raises ConfigError: nothing is written
    if parsed.rows.get(row) is None:
        raise UserError(f"{path}: the new row {row!r} did not parse back (file layout not understood)")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(new_text)
    os.replace(tmp, path)
    return path


def _flat(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(_flat(v, key))
        else:
            out[key] = v
    return out
