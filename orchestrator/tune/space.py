"""The search itself, pure: the study file's tune block as Optuna distributions, sampler and
pruner, a trial's config, and the rows to tune (Targets)."""

from __future__ import annotations

import hashlib
import json
import math
import re
import statistics
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import optuna
from optuna.distributions import BaseDistribution, CategoricalDistribution, FloatDistribution, IntDistribution

from orchestrator.config import RunConfig, set_dotted, validate_tree
from orchestrator.errors import ConfigError, UserError
from orchestrator.storage import QueueStorage
from orchestrator.study import SEED_KEY, ParamSpec, Study, TuneSpec
from orchestrator.util import flatten


def tune_study_name(study: str, row: str, *, overrides: Mapping[str, Any] | None = None) -> str:
    """`tune:<study>:<row>`; a search under a --set (another base config) is another study, `...+set:<digest>`."""
    name = f"tune:{study}:{row}"
    if overrides:
        blob = json.dumps(dict(overrides), sort_keys=True).encode()
        name += f"+set:{hashlib.sha256(blob).hexdigest()[:8]}"
    return name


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
    flat = flatten(base.model_dump(mode="json"))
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


def make_sampler(spec: TuneSpec, *, seed: int, n_trials: int | None) -> optuna.samplers.BaseSampler:
    if spec.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    # TPE's default of 10 random start-up trials would leave nothing for TPE in a small budget.
    startup = 10 if n_trials is None else max(1, min(10, n_trials // 3))
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=startup)


# Pruning defaults (README "Tuning"). A trial is never cut:
# - before PRUNE_MIN_EPOCH: epoch 1 mostly measures the warm-up, and the untrained epoch 0 is not
#   reported at all;
# - before a few trials have completed: a quarter of the budget, at least PRUNE_STARTUP_MIN and at
#   most PRUNE_STARTUP_MAX (so a 4-trial budget prunes at most its last trial);
# - on a gap below the noise floor: the trial's best value so far must lie below the median of
#   the other trials at the same step by more than one validation query AND one binomial standard
#   error at that median (sqrt(m (1 - m) / queries)); NoiseFloorPruner checks it after the pruner.
PRUNE_MIN_EPOCH = 2
PRUNE_STARTUP_MIN, PRUNE_STARTUP_MAX = 3, 5
VAL_QUERIES_ATTR = "val_queries"  # trial user attr: queries of the validation split (the floor's unit)


def pruner_startup(n_trials: int | None) -> int:
    """Completed trials before the first pruning decision."""
    if n_trials is None:
        return PRUNE_STARTUP_MAX
    return min(PRUNE_STARTUP_MAX, max(PRUNE_STARTUP_MIN, n_trials // 4))


def noise_floor(*, reference: float, queries: int) -> float:
    """The smallest gap (objective units) that may prune: one query, and one standard error at `reference`."""
    m = min(1.0, max(0.0, reference))
    return max(1.0 / queries, math.sqrt(m * (1.0 - m) / queries))


class NoiseFloorPruner(optuna.pruners.BasePruner):
    """Prunes only what the wrapped pruner prunes AND what trails its peers by more than the noise floor."""

    def __init__(self, inner: optuna.pruners.BasePruner) -> None:
        self.inner = inner

    def prune(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> bool:
        if not self.inner.prune(study, trial):
            return False
        step = trial.last_step
        queries = trial.user_attrs.get(VAL_QUERIES_ATTR)
        if step is None or not queries:
            return False  # without the validation size there is no floor to judge the gap by
        peers = [t.intermediate_values[step] for t in study.get_trials(deepcopy=False)
                 if t.number != trial.number and step in t.intermediate_values]
        if not peers:
            return False
        reference = statistics.median(peers)
        values = [v for s, v in trial.intermediate_values.items() if s <= step and math.isfinite(v)]
        if not values:
            return True  # nothing finite to compare: the wrapped pruner's call stands
        if study.direction == optuna.study.StudyDirection.MAXIMIZE:
            gap = reference - max(values)
        else:
            gap = min(values) - reference
        return gap > noise_floor(reference=reference, queries=int(queries))


def make_pruner(spec: TuneSpec, *, steps: int, n_trials: int | None) -> optuna.pruners.BasePruner:
    """`steps` = training epochs x tuning seeds (the intermediate values of one full trial)."""
    if spec.second_objective is not None or spec.pruner == "none":
        return optuna.pruners.NopPruner()  # Optuna cannot prune multi-objective trials
    startup = pruner_startup(n_trials)
    inner: optuna.pruners.BasePruner
    if spec.pruner == "median":
        inner = optuna.pruners.MedianPruner(n_startup_trials=startup, n_warmup_steps=PRUNE_MIN_EPOCH)
    elif spec.pruner == "successive_halving":
        inner = optuna.pruners.SuccessiveHalvingPruner(min_resource=PRUNE_MIN_EPOCH, reduction_factor=3,
                                                       bootstrap_count=startup)
    else:
        inner = optuna.pruners.HyperbandPruner(min_resource=PRUNE_MIN_EPOCH, max_resource=max(PRUNE_MIN_EPOCH, steps),
                                               reduction_factor=3, bootstrap_count=startup)
    return NoiseFloorPruner(inner)


def worker_seed(*, sampler_seed: int, worker: str, existing: int) -> int:
    """A sampler seed per worker and session: reproducible for one worker from scratch, but two
    workers (or a resumed session) do not replay the same random start-up points."""
    blob = f"{sampler_seed}:{worker}:{existing}".encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:4], "big")


def slug(text: str) -> str:
    """A name that is safe as one path component: never empty, never `.` or `..`."""
    out = re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")
    return out if out.strip(".") else "row"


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
        return tune_study_name(self.study.name, self.row, overrides=self.study.overrides)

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

    @property
    def metric_names(self) -> list[str]:
        """The objectives' names as Optuna records them (`val/recall@1`, ...)."""
        return [self.spec.objective] + ([self.spec.second_objective] if self.spec.second_objective else [])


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
    sampled = sorted(set(study.overrides) & set(spec.space))
    if sampled:  # the trial's value would silently replace it: the --set would do nothing
        raise UserError(f"--set {sampled[0]}: a key the search space of {src} samples (tune.space); "
                        "drop the --set, or the key from tune.space")
    rows = list(spec.rows) if spec.rows else list(study.rows)
    for r in rows:
        if r not in study.rows:
            raise ConfigError(f"{src}: tune.rows: no row named {r!r} (rows: {', '.join(study.rows)})")
    if row is not None:
        if row not in rows:
            raise UserError(f"--row {row!r}: not a tuned row of {study.name} (tuned: {', '.join(rows)})")
        rows = [row]
    out = [Target(study=study, row=r, spec=spec, base=study.runs_of(r)[0].config) for r in rows]
    for t in out:
        if t.epochs < 1:  # a trial scores its best trained epoch (tune.objective): it needs one
            raise ConfigError(f"{src}: row {t.row!r}: tuning needs train.epochs >= 1, got {t.epochs}")
    return out


def open_study(target: Target, qs: QueueStorage, *, sampler: optuna.samplers.BaseSampler | None = None,
               n_trials: int | None = None) -> optuna.Study:
    try:
        study = optuna.create_study(
            study_name=target.name, storage=qs.storage, load_if_exists=True, directions=target.directions,
            sampler=sampler, pruner=make_pruner(target.spec, steps=target.steps, n_trials=n_trials),
        )
        if study.metric_names != target.metric_names:  # optuna-dashboard's axis names ("Objective 0" without)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # stable since 3.2, still tagged
                study.set_metric_names(target.metric_names)
        return study
    except ValueError as err:  # e.g. the directions changed since the study was created
        raise UserError(f"Optuna study {target.name!r} in {qs.url}: {err}") from None
    except Exception as err:  # an unreachable server surfaces here on first use
        if isinstance(err, UserError):
            raise
        raise UserError(f"storage {qs.url}: {str(err).splitlines()[0]}") from None


