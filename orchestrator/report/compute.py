"""The pure part of a report: finished runs in, the table model out (no I/O).

Values are recomputed from each run's per-query test outcomes where they exist (Recall@N with the
run's own `eval.no_positive` policy, max F1 with the run's own definition), so the point value,
its interval and the paired test all use the same numbers; otherwise the logged metric is used
and the cell has no interval. Delta and p are those of the FIRST metric of the table (the column
they sit beside), on the same split and scope.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from orchestrator import stats, tags
from orchestrator.errors import UserError
from orchestrator.evaluate import max_f1, pr_curve
from orchestrator.report.metrics import (
    BEST_EPOCH,
    F1_DEFINITION_PARAM,
    F1_DEFINITIONS,
    LEGACY_F1_DEFINITION,
    NO_POSITIVE_PARAM,
    NO_POSITIVE_POLICIES,
    MetricName,
    known_metrics,
    parse_metric,
)
from orchestrator.study import DEFAULT_METRICS, Study
from orchestrator.util import suggest

ALPHA = 0.05
MIN_SEEDS = 2
UNTRAINED_EPOCH = 0  # the checkpoint validated before the first training step

# Marks in a row's "marks" column; the footer explains the ones used.
MARK_UNTRAINED = "U"
MARK_NO_PRETRAINED = "P"
MARK_MIXED_NUMERICS = "N"
MARK_MIXED_F1 = "F"
MARKS = {
    MARK_UNTRAINED: "a seed's selected checkpoint is the untrained model (epoch 0): the row did not learn",
    MARK_NO_PRETRAINED: f"compared with the paper's values but trained without pretrained weights "
                        f"({tags.PRETRAINED}=none)",
    MARK_MIXED_NUMERICS: "the row's seeds ran under different torch thread counts, devices or precisions "
                         "(results differ across them)",
    MARK_MIXED_F1: "the row's seeds used different max F1 definitions",
}
# What makes numbers of one config differ between machines (tags by the runner): seeds of one row
# should agree on all of them.
NUMERICS_TAGS = (tags.TORCH_THREADS, tags.BLAS_THREADS, tags.DEVICE, tags.PRECISION)


# --------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class QueryOutcomes:
    """Per-query test outcomes of one run (the columns of evaluate.QueryRecords that matter here)."""

    query: np.ndarray  # (Q,) int, index in the split (pairs queries across runs and rows)
    rank: np.ndarray  # (Q,) int, 1-based rank of the first positive; 0 = no positive in the database
    top1_similarity: np.ndarray  # (Q,) float
    sequence: np.ndarray | None = None  # (Q,) str, the query's test sequence, when the run logged it


@dataclass(frozen=True)
class RunResult:
    row: str
    seed: int
    config_hash: str
    run_id: str
    metrics: Mapping[str, float]  # as logged, our names ("test/recall@1", "best/val/recall@1", "best_epoch")
    duration_s: float | None
    queries: QueryOutcomes | None
    no_positive: str = "exclude"  # the run's eval.no_positive policy
    tags: Mapping[str, str] = field(default_factory=dict)
    params: Mapping[str, str] = field(default_factory=dict)  # the flattened config, as logged

    @property
    def selected_epoch(self) -> int | None:
        """Epoch of the checkpoint the test numbers come from (validation-selected); None if not logged."""
        value = self.metrics.get(BEST_EPOCH)
        return int(value) if value is not None and math.isfinite(value) else None

    @property
    def f1_definition(self) -> str | None:
        """The max F1 definition the run used (tag, else its config); None for runs from before the setting."""
        value = self.tags.get(tags.MAX_F1_DEFINITION) or self.params.get(F1_DEFINITION_PARAM)
        return value or None

    @property
    def f1_computed_as(self) -> str:
        """The definition its max F1 is recomputed with: its own, or for older runs the one they used then."""
        return self.f1_definition or LEGACY_F1_DEFINITION


# --------------------------------------------------------------------------- table model
@dataclass(frozen=True)
class Cell:
    n: int
    mean: float
    std: float
    ci: tuple[float, float]
    delta: float | None  # mean - baseline mean
    best: bool = False


@dataclass(frozen=True)
class RowReport:
    name: str
    switches: Mapping[str, bool | str]
    seeds: int  # finished runs aggregated
    planned_seeds: int
    cells: Mapping[str, Cell]  # metric -> cell
    p_value: float | None  # test of the module effect vs baseline on the table's first metric (raw); None: no test
    p_adjusted: float | None  # Holm-corrected over the comparisons of the family (rows, or rows x sequences)
    test: str  # stats.PAIRED_T | stats.WELCH_T | stats.MCNEMAR_QUERIES (query-level p only) | ""
    reference: Mapping[str, float]  # paper values (recall in percent, max_f1 in [0, 1])
    train_s: float | None  # mean wall time of a run
    params: int | None  # trainable parameters of the row's model (recorded on its runs at training time)
    run_ids: tuple[str, ...] = ()  # in seed order
    run_seeds: tuple[int, ...] = ()
    epochs: tuple[int | None, ...] = ()  # selected checkpoint epoch per run, in seed order
    marks: tuple[str, ...] = ()  # MARKS keys
    delta_ci: tuple[float, float] = (math.nan, math.nan)  # 95% interval of Delta (the test's construction)
    query_p: float | None = None  # one seed in both rows: McNemar's query-level p (never a module test)

    @property
    def flagged(self) -> bool:
        return self.seeds < MIN_SEEDS


@dataclass(frozen=True)
class Report:
    study: str
    description: str
    baseline: str | None
    metrics: tuple[str, ...]
    rows: tuple[RowReport, ...]
    reference_source: str | None
    notes: tuple[str, ...] = field(default_factory=tuple)
    scope: str = ""  # "" = all test queries; else e.g. "sequence 2013_05_28_drive_0000_sync"
    f1_definition: str | None = None  # the runs' max F1 definition ("mixed" when they disagree)
    design: Design | None = None  # the power of the planned design on the compared metric
    no_positive: str | None = None  # the runs' eval.no_positive ("mixed" when they disagree)
    precisions: tuple[str, ...] = ()  # the precisions the runs trained in (their i2ploc.precision tags)
    family: str = ""  # what Holm corrects over when wider than this table's rows (e.g. rows x sequences)

    @property
    def compared_metric(self) -> str | None:
        """The metric Delta and p are about (the first column)."""
        return self.metrics[0] if self.metrics else None


@dataclass(frozen=True)
class Design:
    """The minimal detectable effect of the planned design on the compared metric (stats.power)."""

    seed_sd: float  # pooled within-row SD of one seed's value (metric units: a fraction for R@N)
    sd_df: int  # its degrees of freedom
    seeds: int  # seeds per row as planned (the fewest of the rows compared)
    comparisons: int  # the family Holm corrects over
    mde: float  # NaN below 2 seeds


# --------------------------------------------------------------------------- per-query samples
def _keep(q: QueryOutcomes, *, scope: str | None) -> np.ndarray | None:
    """Mask of the queries in `scope` (None = all); None when the outcomes cannot tell the scope apart."""
    if scope is None:
        return np.ones(q.rank.shape, dtype=bool)
    if q.sequence is None or scope not in set(q.sequence.tolist()):
        return None
    return q.sequence == scope


def query_samples(r: RunResult, metric: MetricName) -> tuple[np.ndarray, np.ndarray] | None:
    """(query indices, per-query samples) a test metric of this run is the statistic of; None if not per-query."""
    q = r.queries
    if q is None or metric.split != "test" or metric.direction != "2d3d":
        return None
    keep = _keep(q, scope=metric.scope)
    if keep is None:
        return None
    if metric.base.startswith("recall@") and metric.base[len("recall@"):].isdigit():
        if r.no_positive == "exclude":
            keep = keep & (q.rank > 0)
        n = int(metric.base.split("@", 1)[1])
        return q.query[keep], ((q.rank > 0) & (q.rank <= n))[keep].astype(np.float64)
    if metric.base == "max_f1":
        # columns: top-1 similarity, top-1 within the radius, the query has a positive
        columns = [q.top1_similarity, (q.rank == 1).astype(np.float64), (q.rank > 0).astype(np.float64)]
        return q.query[keep], np.stack(columns, 1)[keep]
    return None


def _statistic(metric: MetricName, runs: Sequence[RunResult]) -> stats.Statistic | None:
    """None = the per-query mean (closed form in stats); max F1 is a statistic of the whole sample,
    with the runs' definition (evaluate.pr_curve; a row whose seeds disagree is marked F)."""
    if metric.base == "max_f1":
        definition = runs[0].f1_computed_as if runs else "paper"

        def f1(a: np.ndarray) -> float:
            curve = pr_curve(top1_similarity=a[:, 0], top1_is_positive=a[:, 1] > 0.5, has_positive=a[:, 2] > 0.5,
                             definition=definition)  # type: ignore[arg-type]
            return float(max_f1(curve)[0])
        return f1
    return None


def _value(samples: np.ndarray, statistic: stats.Statistic | None) -> float:
    if statistic is None:
        return float(np.mean(samples)) if len(samples) else math.nan
    return statistic(samples)


def run_value(r: RunResult, metric: str) -> float:
    m = parse_metric(metric)
    got = query_samples(r, m)
    if got is not None and len(got[0]):
        return _value(got[1], _statistic(m, [r]))
    value = r.metrics.get(m.logged)
    return float(value) if value is not None else math.nan


def aligned_samples(runs: Sequence[RunResult], metric: MetricName) -> np.ndarray | None:
    """(seeds, common queries[, columns]) samples of the runs on the queries all of them have; None if any lacks them."""
    got = [query_samples(r, metric) for r in runs]
    if not runs or any(g is None for g in got):
        return None
    common = set.intersection(*(set(g[0].tolist()) for g in got))  # type: ignore[index]
    if not common:
        return None
    order = np.array(sorted(common))
    out = []
    for ids, values in got:  # type: ignore[misc]
        pos = {int(i): j for j, i in enumerate(ids)}
        out.append(values[[pos[int(i)] for i in order]])
    return np.stack(out)


# --------------------------------------------------------------------------- the table
def resolve_metrics(requested: Sequence[str], *, results: Sequence[RunResult]) -> tuple[str, ...]:
    """Canonical names of the requested columns; UserError naming the known ones for an unknown name."""
    known = known_metrics(results)
    for r in results:  # what per-query outcomes give, logged or not
        if r.queries is not None:
            scopes = [None, *sorted(set(r.queries.sequence.tolist()))] if r.queries.sequence is not None else [None]
            for scope in scopes:
                prefix = "test/" if scope is None else f"test/{scope}/"
                known.update(f"{prefix}{base}" for base in ("recall@1", "recall@5", "recall@10", "recall@20", "max_f1"))
    out = []
    for text in requested:
        m = parse_metric(text)
        name = m.name
        if any(query_samples(r, m) is not None for r in results):
            known.add(name)  # any recall@N the ranks give
        if results and name not in known:
            listed = sorted(k for k in known if "/" not in k.split("/", 1)[1])  # pooled metrics first
            raise UserError(f"--metric {text!r}: no run of the study logged {name!r}{suggest(name, known)} "
                            f"(known: {', '.join(listed)})")
        out.append(name)
    return tuple(out)


def compute_report(
    study: Study,
    *,
    results: Sequence[RunResult],
    metrics: Sequence[str] | None = None,
    params: Mapping[str, int | None] | None = None,
    n_boot: int = 1000,
    seed: int = 0,
    scope: str = "",
) -> Report:
    """Aggregate finished runs into the table model (pure: no I/O).

    `metrics` None = DEFAULT_METRICS, shown empty where runs lack them; named metrics must be known
    (UserError listing the known ones otherwise).
    """
    metrics = (tuple(parse_metric(m).name for m in DEFAULT_METRICS) if metrics is None
               else resolve_metrics(metrics, results=results))
    by_hash: dict[str, RunResult] = {r.config_hash: r for r in results}
    baseline = study.baseline
    row_runs: dict[str, list[RunResult]] = {}
    for row in study.rows:
        runs = [by_hash[r.config_hash] for r in study.runs_of(row) if r.config_hash in by_hash]
        row_runs[row] = sorted(runs, key=lambda r: r.seed)

    cells = {row: {m: _cell(runs, parse_metric(m), n_boot=n_boot, seed=seed) for m in metrics}
             for row, runs in row_runs.items()}
    _mark_deltas_and_best(cells, baseline=baseline, metrics=metrics)
    tests = _tests(row_runs, baseline=baseline, metric=metrics[0] if metrics else None, n_boot=n_boot, seed=seed)
    compared = [row for row in study.rows if tests[row].p_value is not None]
    adjusted = dict(zip(compared, stats.holm([tests[r].p_value for r in compared]), strict=True))

    ref = study.spec.reference
    rows = []
    for row, runs in row_runs.items():
        durations = [r.duration_s for r in runs if r.duration_s is not None]
        reference = dict(ref.values.get(row, {})) if ref else {}
        t = tests[row]
        rows.append(RowReport(
            name=row, switches=study.switch_values().get(row, {}), seeds=len(runs),
            planned_seeds=len(study.runs_of(row)), cells=cells[row], p_value=t.p_value,
            p_adjusted=adjusted.get(row), test=t.test, reference=reference,
            train_s=float(np.mean(durations)) if durations else None,
            params=(params or {}).get(row) or recorded_parameters(runs),
            run_ids=tuple(r.run_id for r in runs), run_seeds=tuple(r.seed for r in runs),
            epochs=tuple(r.selected_epoch for r in runs), marks=_marks(runs, compared_with_paper=bool(reference)),
            delta_ci=t.interval, query_p=t.query_p,
        ))
    definitions = {r.f1_computed_as for r in results}
    f1_definition = definitions.pop() if len(definitions) == 1 else ("mixed" if definitions else None)
    policies = {_no_positive(r) for r in results}
    report = Report(study=study.name, description=study.spec.description, baseline=baseline, metrics=metrics,
                    rows=tuple(rows), reference_source=ref.source if ref else None, scope=scope,
                    f1_definition=f1_definition,
                    no_positive=policies.pop() if len(policies) == 1 else ("mixed" if policies else None),
                    precisions=tuple(sorted({r.tags[tags.PRECISION] for r in results if r.tags.get(tags.PRECISION)})))
    report = replace(report, design=design_of(report, row_runs=row_runs, comparisons=len(compared)))
    return replace(report, notes=tuple(table_notes(report, results=results)))


def _no_positive(r: RunResult) -> str:
    """The policy the run logged (its flattened config), else the one its RunResult was read with."""
    return r.params.get(NO_POSITIVE_PARAM) or r.no_positive


def recorded_parameters(runs: Sequence[RunResult]) -> int | None:
    """Trainable parameters as the runner recorded them at training time (tag); None for older runs."""
    for r in runs:
        value = r.tags.get(tags.PARAMS_TRAINABLE)
        if value and value.isdigit():
            return int(value)
    return None


def design_of(report: Report, *, row_runs: Mapping[str, Sequence[RunResult]], comparisons: int,
              seeds: int | None = None) -> Design | None:
    """The MDE of the planned design: seed SD pooled within the rows on the compared metric, the fewest
    planned seeds of a row (or `seeds`), Holm over `comparisons` (at least one); None without a seed SD."""
    metric = report.compared_metric
    if metric is None or report.baseline is None:
        return None
    groups = [[run_value(r, metric) for r in runs] for runs in row_runs.values()]
    sd, df = stats.pooled_seed_sd(groups)
    if not df:
        return None
    k = seeds if seeds is not None else min((r.planned_seeds for r in report.rows), default=0)
    family = max(1, comparisons or len(report.rows) - 1)
    return Design(seed_sd=sd, sd_df=df, seeds=k, comparisons=family,
                  mde=stats.minimal_detectable_effect(seed_sd=sd, seeds=k, comparisons=family))


def _cell(runs: Sequence[RunResult], metric: MetricName, *, n_boot: int, seed: int) -> Cell:
    summary = stats.summarize([run_value(r, metric.name) for r in runs])
    samples = aligned_samples(runs, metric)
    ci = (math.nan, math.nan)
    if samples is not None:
        iv = stats.seed_query_interval(samples=samples, statistic=_statistic(metric, runs), n_boot=n_boot,
                                       seed=seed)
        # R@N and max F1 lie in [0, 1]: the part of an interval outside it (2 seeds that disagree on a small
        # split give a wide pivot) holds no possible value, and clipping it loses no coverage
        ci = (max(iv.low, 0.0), min(iv.high, 1.0))
    return Cell(n=summary.n, mean=summary.mean, std=summary.std, ci=ci, delta=None)


def _mark_deltas_and_best(cells: dict[str, dict[str, Cell]], *, baseline: str | None,
                          metrics: Sequence[str]) -> None:
    for metric in metrics:
        base = cells.get(baseline, {}).get(metric) if baseline else None
        for row, row_cells in cells.items():
            c = row_cells[metric]
            if base is not None and row != baseline and c.n and base.n:
                row_cells[metric] = replace(c, delta=c.mean - base.mean)
        means = {row: cells[row][metric].mean for row in cells if cells[row][metric].n}
        if means:  # best = highest mean (every metric shown is higher-is-better)
            top = max(means.values())
            for row, value in means.items():
                if value == top:
                    cells[row][metric] = replace(cells[row][metric], best=True)


@dataclass(frozen=True)
class RowTest:
    p_value: float | None = None
    test: str = ""
    interval: tuple[float, float] = (math.nan, math.nan)
    query_p: float | None = None


def paired_rows(base: Sequence[RunResult], other: Sequence[RunResult]) -> bool:
    """Whether a seed-paired test applies: the same seed numbers in both rows, and every run of both
    recorded the same trainable parameter shapes (then a seed fixes initialisation and data order in
    both). Runs without the recorded shapes (older runs) are compared unpaired."""
    if sorted(r.seed for r in base) != sorted(r.seed for r in other):
        return False
    shapes = {r.tags.get(tags.PARAM_SHAPES) for r in (*base, *other)}
    return len(shapes) == 1 and None not in shapes and "" not in shapes


def _tests(row_runs: Mapping[str, list[RunResult]], *, baseline: str | None, metric: str | None, n_boot: int,
           seed: int) -> dict[str, RowTest]:
    out = {row: RowTest() for row in row_runs}
    if baseline is None or metric is None or not row_runs.get(baseline):
        return out
    m = parse_metric(metric)
    base_runs = row_runs[baseline]
    for row, runs in row_runs.items():
        if row == baseline or not runs:
            continue
        # Both rows on the queries every run of either has: the same indices are resampled for all. Runs are
        # in seed order, so a paired test lines up the same seed numbers.
        samples = aligned_samples([*base_runs, *runs], m)
        if samples is None:
            continue
        k = len(base_runs)
        base, other = samples[:k], samples[k:]
        statistic = _statistic(m, base_runs)
        if k == 1 and len(runs) == 1:
            q = stats.query_level_test(base=base, other=other) if statistic is None else None
            out[row] = RowTest(test=stats.MCNEMAR_QUERIES if q is not None else "", query_p=q)
            continue
        d = stats.difference(base=base, other=other, paired=paired_rows(base_runs, runs), statistic=statistic,
                             n_boot=n_boot, seed=seed)
        if not d.test:  # one seed in one of the rows: Delta only
            continue
        out[row] = RowTest(p_value=d.p_value, test=d.test, interval=(d.low, d.high))
    return out


def _marks(runs: Sequence[RunResult], *, compared_with_paper: bool) -> tuple[str, ...]:
    marks = []
    if any(r.selected_epoch == UNTRAINED_EPOCH for r in runs):
        marks.append(MARK_UNTRAINED)
    if compared_with_paper and any(r.tags.get(tags.PRETRAINED) == "none" for r in runs):
        marks.append(MARK_NO_PRETRAINED)
    if any(len({_numerics(r, t) for r in runs if r.tags.get(t)}) > 1 for t in NUMERICS_TAGS):
        marks.append(MARK_MIXED_NUMERICS)
    if len({r.f1_computed_as for r in runs}) > 1:
        marks.append(MARK_MIXED_F1)
    return tuple(marks)


def _numerics(r: RunResult, tag: str) -> object:
    value = r.tags[tag]
    # the BLAS/OpenMP pools: the same settings whether a pool is listed once or, loaded again, twice
    return frozenset(value.split(";")) if tag == tags.BLAS_THREADS else value


def table_notes(report: Report, *, results: Sequence[RunResult]) -> list[str]:
    """The lines under the table: estimand, tests, design, protocol, marks."""
    notes = []
    metric = report.compared_metric
    compared = sum(r.p_value is not None for r in report.rows)
    if metric and report.baseline is not None and any(r.cells[metric].delta is not None for r in report.rows):
        notes.append(
            f"Δ: {metric} of the row minus '{report.baseline}', as an expected value over training seeds and test-query "
            "sets, on the queries both rows have; its 95% interval and p come from one construction (the interval "
            "holds the differences the test would not reject)")
    if compared and metric:
        used = sorted({r.test for r in report.rows if r.p_value is not None})
        notes.append(f"p two-sided, Holm-corrected over {report.family or f'{compared} comparisons'}, "
                     f"* = p < {ALPHA}; test per row: "
                     + "; ".join(f"{t} = {stats.TESTS[t]}" for t in used))
    elif report.baseline is not None and metric and not any(r.test for r in report.rows):
        notes.append(f"no paired test: {metric} has no per-query outcomes in these runs (logged values only)")
    if any(r.query_p is not None for r in report.rows):
        notes.append("q = query-level McNemar p of two single runs (one seed per row): these two runs differ on these "
                     "queries; it is not evidence about the module (seed-to-seed variance is not in it), so no star")
    d = report.design
    if d is not None and metric:
        f, unit = (100.0, " points") if parse_metric(metric).base.startswith("recall@") else (1.0, "")
        mde = "not defined below 2 seeds" if not math.isfinite(d.mde) else f"{d.mde * f:.1f}{unit}"
        notes.append(f"design: minimal detectable effect on {metric} at power 0.8 with {d.seeds} seeds per row, Holm over "
                     f"{d.comparisons} comparisons (unpaired): {mde}; seed SD {d.seed_sd * f:.2f}{unit} pooled within "
                     f"rows ({d.sd_df} df); `i2ploc study plan {report.study} --power --effect E` gives seeds per row")
    if report.no_positive is not None and metric and parse_metric(metric).base.startswith("recall@"):
        notes.append(f"no positive: {NO_POSITIVE_POLICIES.get(report.no_positive, report.no_positive)} "
                     f"(eval.no_positive={report.no_positive})")
    if report.precisions:  # the same table on every CPU needs the same arithmetic (bf16 vs fp32 differ)
        notes.append("trained in " + " and ".join(report.precisions)
                     + (" (mixed: rows are not comparable)" if len(report.precisions) > 1 else ""))
    single = [r.name for r in report.rows if r.seeds == 1]
    if single:
        notes.append(f"† = one finished seed ({', '.join(single)}): seed variance is not accounted for in its "
                     "interval (it covers the sample of test queries only); its Δ has no interval and no test of the "
                     "module effect")
    used = sorted({m for r in report.rows for m in r.marks})
    notes += [f"{m} = {MARKS[m]}" for m in used]
    if report.f1_definition is not None and any(parse_metric(m).base == "max_f1" for m in report.metrics):
        legacy = any(r.f1_definition is None for r in results)
        notes.append(f"max F1: {F1_DEFINITIONS.get(report.f1_definition, report.f1_definition)}"
                     + (" (some runs predate the logged definition: theirs is the one they used)" if legacy else ""))
    return notes
