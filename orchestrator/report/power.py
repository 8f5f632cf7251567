"""Power up front: what a study's design can detect, and the seeds per row it needs (`study plan --power`).

The seed SD comes from the study's own finished runs when any row has two (a pilot: the pooled within-row
SD of one seed's value on the compared metric, query noise included), else from the caller (`--seed-sd`);
with neither there is no default: a UserError says what to give. The design is unpaired with equal seed
SDs, Holm over the study's comparisons (stats.power: its strictest step, alpha / m).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from orchestrator import stats
from orchestrator.errors import UserError
from orchestrator.report.compute import RunResult, run_value
from orchestrator.report.metrics import parse_metric
from orchestrator.study import DEFAULT_METRICS, Study

TARGET_POWER = 0.8


@dataclass(frozen=True)
class ComparisonPower:
    row: str
    seeds: int  # planned seeds per row of this comparison (the fewer of the row's and the baseline's)
    mde: float  # in the metric's printed unit (points for recall@N); NaN below 2 seeds
    power: float  # of the planned design at `effect`
    seeds_needed: int | None  # per row, for TARGET_POWER at `effect`; None beyond 500


@dataclass(frozen=True)
class PowerPlan:
    study: str
    metric: str
    unit: str  # " points" for recall@N, "" for F1 / AP
    effect: float
    seed_sd: float  # printed unit
    source: str  # where the seed SD comes from
    comparisons: tuple[ComparisonPower, ...]


def power_plan(study: Study, *, results: Sequence[RunResult], effect: float = 5.0, seed_sd: float | None = None,
               metric: str | None = None) -> PowerPlan:
    """The plan of every comparison against the baseline (pure: finished results in)."""
    if study.baseline is None:
        raise UserError(f"study {study.name!r} has no baseline: there is no comparison to plan the power of")
    if not (math.isfinite(effect) and effect > 0):
        raise UserError(f"--effect {effect}: must be a positive number (in points of the metric for recall@N)")
    if seed_sd is not None and not (math.isfinite(seed_sd) and seed_sd >= 0):
        raise UserError(f"--seed-sd {seed_sd}: must be a finite number >= 0")
    rule = study.spec.seed_rule
    metric = parse_metric(metric or (rule.until.metric if rule else DEFAULT_METRICS[0])).name
    factor, unit = (100.0, " points") if parse_metric(metric).base.startswith("recall@") else (1.0, "")
    by_row: dict[str, list[float]] = {}
    for r in results:
        by_row.setdefault(r.row, []).append(run_value(r, metric))
    pooled, df = stats.pooled_seed_sd(list(by_row.values()))
    if df:
        sd = pooled * factor
        runs = sum(len(v) for v in by_row.values())
        source = f"the study's {runs} finished runs (pooled within-row SD of {metric}, {df} df)"
        if seed_sd is not None:
            source += f"; --seed-sd {seed_sd:g} not used"
    elif seed_sd is not None:
        sd, source = seed_sd, "--seed-sd"
    else:
        raise UserError(f"study {study.name!r}: no row has 2 finished seeds to estimate the seed SD from; give "
                        f"--seed-sd (the seed-to-seed SD of {metric}{' in points' if unit else ''}, e.g. 4.8 for cpu-modules)")
    rows = [row for row in study.rows if row != study.baseline]
    planned = {row: (rule.start if rule else len(study.runs_of(row))) for row in study.rows}
    out = []
    for row in rows:
        k = min(planned[row], planned[study.baseline])
        out.append(ComparisonPower(
            row=row, seeds=k, mde=stats.minimal_detectable_effect(seed_sd=sd, seeds=k, comparisons=len(rows)),
            power=stats.power(effect=effect, seed_sd=sd, seeds=k, comparisons=len(rows)),
            seeds_needed=stats.seeds_for_power(effect=effect, seed_sd=sd, comparisons=len(rows))))
    return PowerPlan(study=study.name, metric=metric, unit=unit, effect=effect, seed_sd=sd, source=source,
                     comparisons=tuple(out))


def power_lines(plan: PowerPlan) -> list[str]:
    """The plan as lines for the terminal (one per comparison, then the summary)."""
    u = plan.unit
    m = len(plan.comparisons)
    lines = [f"power of {plan.study} on {plan.metric}: seed SD {plan.seed_sd:.2f}{u} from {plan.source}; "
             f"two-sided alpha 0.05, Holm over {m} comparisons (unpaired design; paired seeds can only help)"]
    for c in plan.comparisons:
        mde = "-" if not math.isfinite(c.mde) else f"{c.mde:.1f}{u}"
        power = "-" if not math.isfinite(c.power) else f"{c.power:.2f}"
        need = "more than 500" if c.seeds_needed is None else str(c.seeds_needed)
        lines.append(f"  {c.row}: {c.seeds} seeds per row as planned -> minimal detectable effect {mde} "
                     f"(power {TARGET_POWER}); power at {plan.effect:g}{u}: {power}; seeds per row for power "
                     f"{TARGET_POWER} at {plan.effect:g}{u}: {need}")
    return lines


def study_power_lines(study: Study, *, effect: float = 5.0, seed_sd: float | None = None) -> list[str]:
    """`i2ploc study plan NAME --power`: reads the study's finished runs (a pilot) from the tracking store."""
    from orchestrator.report.load import load_results

    return power_lines(power_plan(study, results=load_results(study), effect=effect, seed_sd=seed_sd))
