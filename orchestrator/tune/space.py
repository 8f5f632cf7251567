"""The search itself, pure: the study file's tune block as Optuna distributions, sampler and
pruner, a trial's config, and the rows to tune (Targets)."""

from __future__ import annotations

import hashlib
import re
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


def tune_study_name(study: str, row: str) -> str:
    return f"tune:{study}:{row}"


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


