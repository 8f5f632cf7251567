"""Paper-style ablation tables: seed aggregation, intervals, paired tests, exports.

`build_report(study)` reads the study's FINISHED runs from the tracking store (one per config
hash) with their per-query test outcomes (`test_queries_2d3d.csv`, logged by the runner);
`compute_report(...)` is the pure part (results in, table model out); `render(...)` turns the
table into rich / Markdown / LaTeX / CSV. Recall@N is computed from the per-query ranks with the
run's own `eval.no_positive` policy, so the point value, its interval and the paired test all
use the same numbers.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from orchestrator import stats
from orchestrator.evaluate import max_f1, pr_curve
from orchestrator.study import DEFAULT_METRICS, Study

log = logging.getLogger(__name__)

Format = Literal["rich", "md", "latex", "csv"]
FORMATS: tuple[str, ...] = ("rich", "md", "latex", "csv")
QUERIES_ARTIFACT = "{split}_queries_2d3d.csv"
SIGNIFICANCE_METRIC = "recall@1"  # paired tests use per-query top-1 outcomes
ALPHA = 0.05
MIN_SEEDS = 2
_SHORT = {"recall@1": "R@1", "recall@5": "R@5", "recall@10": "R@10", "recall@15": "R@15", "recall@20": "R@20",
          "max_f1": "max F1", "ap": "AP"}


# --------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class QueryOutcomes:
    """Per-query test outcomes of one run (the columns of evaluate.QueryRecords that matter here)."""

    query: np.ndarray  # (Q,) int, index in the split (pairs queries across rows)
    rank: np.ndarray  # (Q,) int, 1-based rank of the first positive; 0 = no positive in the database
    top1_similarity: np.ndarray  # (Q,) float

    @classmethod
    def from_csv(cls, text: str) -> QueryOutcomes:
        rows = list(csv.DictReader(io.StringIO(text)))
        return cls(query=np.array([int(r["query"]) for r in rows], dtype=np.int64),
                   rank=np.array([int(r["first_positive_rank"]) for r in rows], dtype=np.int64),
                   top1_similarity=np.array([float(r["top1_similarity"]) for r in rows], dtype=np.float64))


@dataclass(frozen=True)
class RunResult:
    row: str
    seed: int
    config_hash: str
    run_id: str
    metrics: Mapping[str, float]  # as logged ("test/recall@1", ...)
    duration_s: float | None
    queries: QueryOutcomes | None
    no_positive: str = "exclude"  # the run's eval.no_positive policy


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
    p_value: float | None  # paired test vs baseline on top-1 outcomes (raw)
    p_adjusted: float | None  # Holm-corrected over the rows compared
    test: str  # "mcnemar" | "paired-bootstrap" | ""
    reference: Mapping[str, float]  # paper values (recall in percent, max_f1 in [0, 1])
    train_s: float | None  # mean wall time of a run
    params: int | None  # trainable parameters of the row's model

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


# --------------------------------------------------------------------------- computing
def metric_name(metric: str) -> tuple[str, str]:
    """"test/recall@1" -> ("test", "recall@1"); a bare name means the test split."""
    split, sep, name = metric.partition("/")
    return (split, name) if sep else ("test", split)


def per_query_values(q: QueryOutcomes, *, name: str, no_positive: str) -> np.ndarray | None:
    """The per-query samples a metric is the mean (or statistic) of; None when not per-query."""
    keep = q.rank > 0 if no_positive == "exclude" else np.ones_like(q.rank, dtype=bool)
    if name.startswith("recall@"):
        n = int(name.split("@", 1)[1])
        return ((q.rank > 0) & (q.rank <= n))[keep].astype(np.float64)
    if name == "max_f1":
        # columns: top-1 similarity, top-1 is a positive, query has a positive
        return np.stack([q.top1_similarity, (q.rank == 1).astype(np.float64), (q.rank > 0).astype(np.float64)], 1)
    return None


def _statistic(name: str) -> stats.Statistic:
    if name == "max_f1":
        def f1(a: np.ndarray) -> float:
            curve = pr_curve(top1_similarity=a[:, 0], top1_is_positive=a[:, 1] > 0.5, has_positive=a[:, 2] > 0.5)
            return float(max_f1(curve)[0])
        return f1
    return lambda a: float(np.mean(a)) if len(a) else math.nan


def run_value(r: RunResult, metric: str) -> float:
    split, name = metric_name(metric)
    if r.queries is not None and split == "test":
        samples = per_query_values(r.queries, name=name, no_positive=r.no_positive)
        if samples is not None:
            return _statistic(name)(samples)
    for key in (metric, f"{split}/{name}", metric.replace("@", "_at_"), f"{split}/{name}".replace("@", "_")):
        if key in r.metrics:
            return float(r.metrics[key])
    return math.nan


def compute_report(
    study: Study,
    *,
    results: Sequence[RunResult],
    metrics: Sequence[str] = DEFAULT_METRICS,
    params: Mapping[str, int | None] | None = None,
    n_boot: int = 2000,
    seed: int = 0,
) -> Report:
    """Aggregate finished runs into the table model (pure: no I/O)."""
    by_hash: dict[str, RunResult] = {r.config_hash: r for r in results}
    switches = study.switch_values()
    baseline = study.baseline
    notes: list[str] = []
    row_runs: dict[str, list[RunResult]] = {}
    for row in study.rows:
        row_runs[row] = [by_hash[r.config_hash] for r in study.runs_of(row) if r.config_hash in by_hash]

    cells: dict[str, dict[str, Cell]] = {}
    for row, runs in row_runs.items():
        cells[row] = {}
        for metric in metrics:
            values = [run_value(r, metric) for r in runs]
            summary = stats.summarize(values)
            split, name = metric_name(metric)
            samples = [per_query_values(r.queries, name=name, no_positive=r.no_positive)
                       for r in runs if r.queries is not None and split == "test"]
            samples = [s for s in samples if s is not None]
            ci = (stats.bootstrap_interval(samples=samples, statistic=_statistic(name), n_boot=n_boot, seed=seed)
                  if samples and len(samples) == len(runs) else (math.nan, math.nan))
            cells[row][metric] = Cell(n=summary.n, mean=summary.mean, std=summary.std, ci=ci, delta=None)

    if baseline is not None and baseline in cells:
        for row in cells:
            for metric in metrics:
                c, b = cells[row][metric], cells[baseline][metric]
                delta = c.mean - b.mean if row != baseline and c.n and b.n else None
                cells[row][metric] = Cell(n=c.n, mean=c.mean, std=c.std, ci=c.ci, delta=delta)
    for metric in metrics:  # best = highest mean (every shown metric is higher-is-better)
        means = {row: cells[row][metric].mean for row in cells if cells[row][metric].n}
        if means:
            top = max(means.values())
            for row, m in means.items():
                if m == top:
                    c = cells[row][metric]
                    cells[row][metric] = Cell(n=c.n, mean=c.mean, std=c.std, ci=c.ci, delta=c.delta, best=True)

    tests: dict[str, tuple[float | None, str]] = {row: (None, "") for row in study.rows}
    if baseline is not None:
        base_runs = row_runs.get(baseline, [])
        for row, runs in row_runs.items():
            if row != baseline:
                tests[row] = _paired_test(runs, base_runs, n_boot=max(n_boot, 5000), seed=seed)
    compared = [row for row in study.rows if tests[row][0] is not None]
    adjusted = dict(zip(compared, stats.holm([tests[r][0] for r in compared]), strict=True))
    if compared:
        notes.append(f"p: paired test of per-query top-1 hits against '{baseline}' (McNemar exact with one seed "
                     f"per row, else paired bootstrap over seed-averaged hits), Holm-corrected over {len(compared)} "
                     f"rows; * = p < {ALPHA}")
    if any(len(runs) < MIN_SEEDS for runs in row_runs.values()):
        notes.append(f"† = fewer than {MIN_SEEDS} finished seeds: no spread, read the row with care")

    ref = study.spec.reference
    rows = []
    for row, runs in row_runs.items():
        durations = [r.duration_s for r in runs if r.duration_s is not None]
        rows.append(RowReport(
            name=row, switches=switches.get(row, {}), seeds=len(runs), planned_seeds=len(study.runs_of(row)),
            cells=cells[row], p_value=tests[row][0], p_adjusted=adjusted.get(row), test=tests[row][1],
            reference=dict(ref.values.get(row, {})) if ref else {},
            train_s=float(np.mean(durations)) if durations else None,
            params=(params or {}).get(row),
        ))
    return Report(study=study.name, description=study.spec.description, baseline=baseline, metrics=tuple(metrics),
                  rows=tuple(rows), reference_source=ref.source if ref else None, notes=tuple(notes))


def _paired_test(runs: Sequence[RunResult], base: Sequence[RunResult], *, n_boot: int,
                 seed: int) -> tuple[float | None, str]:
    a, b = _aligned_hits(base), _aligned_hits(runs)
    if a is None or b is None:
        return None, ""
    common = sorted(set(a) & set(b))
    if not common:
        return None, ""
    if len(base) == 1 and len(runs) == 1:
        return stats.mcnemar_exact(a=np.array([a[q] for q in common]) > 0.5,
                                   b=np.array([b[q] for q in common]) > 0.5), "mcnemar"
    return stats.paired_bootstrap_p(a=np.array([a[q] for q in common]), b=np.array([b[q] for q in common]),
                                    n_boot=n_boot, seed=seed), "paired-bootstrap"


def _aligned_hits(runs: Sequence[RunResult]) -> dict[int, float] | None:
    """query index -> top-1 hit rate over the runs' seeds (only queries every run has, with a positive)."""
    if not runs or any(r.queries is None for r in runs):
        return None
    maps = []
    for r in runs:
        q = r.queries
        assert q is not None
        keep = q.rank > 0 if r.no_positive == "exclude" else np.ones_like(q.rank, dtype=bool)
        maps.append({int(i): float(k == 1) for i, k in zip(q.query[keep], q.rank[keep], strict=True)})
    common = set.intersection(*(set(m) for m in maps))
    return {i: float(np.mean([m[i] for m in maps])) for i in common}


# --------------------------------------------------------------------------- reading the store
def load_results(study: Study, *, cache: Path | None = None) -> list[RunResult]:
    """The latest FINISHED run per config hash of the study, with its per-query test outcomes."""
    from orchestrator import tracking

    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # no bars in a report
    planned = {r.config_hash: r for r in study.unique_runs()}
    latest: dict[str, tracking.RunSummary] = {}
    for rec in tracking.find_runs(experiment=study.name):
        h = rec.tags.get("i2ploc.config_hash")
        if h in planned and rec.status == "FINISHED":
            latest[h] = rec
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        dst = cache or Path(tmp)
        for h, rec in latest.items():
            run = planned[h]
            queries = None
            name = QUERIES_ARTIFACT.format(split="test")
            try:
                path = tracking.download_artifact(rec.run_id, name, dst=dst / rec.run_id)
                queries = QueryOutcomes.from_csv(path.read_text())
            except Exception as err:  # an older run without per-query outcomes: point values only
                log.debug("no %s for run %s: %s", name, rec.run_id, err)
            duration = rec.end_s - rec.start_s if rec.end_s and rec.start_s else None
            out.append(RunResult(row=run.row, seed=run.seed, config_hash=h, run_id=rec.run_id, metrics=rec.metrics,
                                 duration_s=duration, queries=queries, no_positive=run.config.eval.no_positive))
    return out


def row_parameters(study: Study) -> dict[str, int | None]:
    """Trainable parameters of each row's model (built on CPU from its config, weights not loaded)."""
    try:
        from models.i2ploc import build_model
    except ImportError:
        return {}
    counts: dict[str, int | None] = {}
    cache: dict[str, int | None] = {}
    for row in study.rows:
        model_cfg = study.runs_of(row)[0].config.model.model_copy(update={"pretrained": None})
        key = model_cfg.model_dump_json()
        if key not in cache:
            try:
                model = build_model(model_cfg)
                cache[key] = sum(p.numel() for p in model.parameters() if p.requires_grad)
            except Exception as err:  # a model that cannot be built here is reported, not fatal for the table
                log.warning("could not count parameters of row %s: %s", row, err)
                cache[key] = None
        counts[row] = cache[key]
    return counts


def build_report(study: Study, *, metrics: Sequence[str] = DEFAULT_METRICS, n_boot: int = 2000) -> Report:
    return compute_report(study, results=load_results(study), metrics=metrics, params=row_parameters(study),
                          n_boot=n_boot)


def study_plot_inputs(
    report: Report, *, results: Sequence[RunResult], max_n: int = 25
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """(values, low, high) of shape (rows, metrics) and {row: (ns, mean recall@N over seeds)}.

    The inputs of `diagnostics.write_study_plots`; NaN where a row has no value.
    """
    from orchestrator import evaluate

    shape = (len(report.rows), len(report.metrics))
    values, low, high = (np.full(shape, np.nan) for _ in range(3))
    for i, row in enumerate(report.rows):
        for j, metric in enumerate(report.metrics):
            cell = row.cells.get(metric)
            if cell is not None and cell.n:
                values[i, j], (low[i, j], high[i, j]) = cell.mean, cell.ci
    ns = np.arange(1, max_n + 1)
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for row in report.rows:
        per_seed = [
            [evaluate.recall_at(first_positive_rank=r.queries.rank, ns=ns, no_positive=r.no_positive)[int(n)]
             for n in ns]
            for r in results if r.row == row.name and r.queries is not None
        ]
        if per_seed:
            curves[row.name] = (ns, np.nanmean(np.asarray(per_seed, dtype=float), axis=0))
    return values, low, high, curves


# --------------------------------------------------------------------------- rendering
def _scale(metric: str) -> tuple[float, int]:
    """Display factor and decimals: recall in percent (as papers print it), F1 / AP as fractions."""
    name = metric_name(metric)[1]
    return (100.0, 1) if name.startswith("recall@") else (1.0, 3)


def _num(x: float | None, metric: str, *, signed: bool = False) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    f, d = _scale(metric)
    return f"{x * f:+.{d}f}" if signed else f"{x * f:.{d}f}"


def _p(p: float | None) -> str:
    if p is None or not math.isfinite(p):
        return ""
    return f"{p:.3f}" if p >= 0.001 else "<0.001"


def _detail_metrics(report: Report, *, compact: bool) -> list[str]:
    """Metrics shown with their interval and paper value: all, or (compact, for a terminal) the first."""
    return list(report.metrics[:1]) if compact else list(report.metrics)


def _headers(report: Report, *, compact: bool = False) -> list[str]:
    switch_cols = list(report.rows[0].switches) if report.rows else []
    detail = _detail_metrics(report, compact=compact)
    heads = ["row", *switch_cols, "seeds"]
    for m in report.metrics:
        heads.append(_SHORT.get(metric_name(m)[1], m))
        if m in detail:
            heads.append("95% CI")
    if report.baseline is not None:
        heads += [f"Δ{_SHORT['recall@1']}", "p (Holm)"]
    if report.reference_source:
        heads += [f"paper {_SHORT.get(metric_name(m)[1], m)}" for m in detail]
    heads += ["time/run", "params"]
    return heads


def _text_rows(report: Report, *, bold: Any, check: tuple[str, str], compact: bool = False) -> list[list[str]]:
    detail = _detail_metrics(report, compact=compact)
    out = []
    base_metric = next((m for m in report.metrics if metric_name(m)[1] == SIGNIFICANCE_METRIC), None)
    for r in report.rows:
        name = r.name + (" †" if r.flagged else "") + (" (baseline)" if r.name == report.baseline else "")
        cells = [name]
        cells += [(check[0] if v else check[1]) if isinstance(v, bool) else str(v) for v in r.switches.values()]
        cells.append(f"{r.seeds}/{r.planned_seeds}")
        for m in report.metrics:
            c = r.cells[m]
            value = "–" if c.n == 0 else _num(c.mean, m) + (f" ± {_num(c.std, m)}" if math.isfinite(c.std) else "")
            cells.append(bold(value) if c.best else value)
            if m in detail:
                cells.append(f"[{_num(c.ci[0], m)}, {_num(c.ci[1], m)}]" if c.n and math.isfinite(c.ci[0]) else "")
        if report.baseline is not None:
            c = r.cells[base_metric] if base_metric else None
            cells.append(_num(c.delta, base_metric, signed=True) if c and c.delta is not None else "")
            star = "*" if r.p_adjusted is not None and r.p_adjusted < ALPHA else ""
            cells.append(_p(r.p_adjusted) + star)
        if report.reference_source:
            for m in detail:
                v = r.reference.get(metric_name(m)[1])
                # references are stored as printed (recall already in percent)
                cells.append("" if v is None else f"{v:.2f}")
        cells.append(_duration(r.train_s))
        cells.append(f"{r.params / 1e6:.2f} M" if r.params else "")
        out.append(cells)
    return out


def _duration(s: float | None) -> str:
    if s is None:
        return ""
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def render(report: Report, *, fmt: Format) -> Any:
    """rich -> a rich Table (print it with a console); md / latex / csv -> a string."""
    if fmt == "csv":
        return _csv(report)
    if fmt == "md":
        return _markdown(report)
    if fmt == "latex":
        return _latex(report)
    if fmt == "rich":
        return _rich(report)
    raise ValueError(f"fmt must be one of {FORMATS}, got {fmt=}")


def _markdown(report: Report) -> str:
    heads = _headers(report)
    rows = _text_rows(report, bold=lambda s: f"**{s}**", check=("✓", ""))
    lines = [f"### {report.study}" + (f": {report.description}" if report.description else ""), "",
             "| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in rows]
    lines.append("")
    lines += [f"- {n}" for n in _footer(report)]
    return "\n".join(lines) + "\n"


def _latex(report: Report) -> str:
    heads = _headers(report)
    esc = _latex_escape
    # sentinels survive escaping and become LaTeX commands afterwards
    rows = _text_rows(report, bold=lambda s: "\x00B" + s + "\x00E", check=("\x00C", ""))
    lines = ["\\begin{table}[t]", "\\centering", "\\small",
             "\\begin{tabular}{l" + "c" * (len(heads) - 1) + "}", "\\toprule",
             " & ".join(esc(h) for h in heads) + " \\\\", "\\midrule"]
    for row in rows:
        cells = (esc(c).replace("\x00B", "\\textbf{").replace("\x00E", "}").replace("\x00C", "\\checkmark")
                 for c in row)
        lines.append(" & ".join(cells) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}",
              "\\caption{" + esc(f"{report.study}: {report.description}. " + " ".join(_footer(report))) + "}",
              "\\end{table}"]
    return "\n".join(lines) + "\n"


def _latex_escape(s: str) -> str:
    for a, b in (("\\", "\\textbackslash{}"), ("&", "\\&"), ("%", "\\%"), ("_", "\\_"), ("#", "\\#"),
                 ("±", "$\\pm$"), ("Δ", "$\\Delta$"), ("†", "$^\\dagger$"), ("–", "--"), ("<", "$<$")):
        s = s.replace(a, b)
    return s


def _rich(report: Report) -> Any:
    from rich.table import Table

    heads = _headers(report, compact=True)
    table = Table(title=f"{report.study}" + (f" — {report.description}" if report.description else ""),
                  caption="\n".join(_footer(report)), caption_justify="left")
    for i, h in enumerate(heads):
        table.add_column(h, justify="left" if i == 0 else "right", no_wrap=i == 0)
    for row in _text_rows(report, bold=lambda s: f"[bold]{s}[/bold]", check=("✓", ""), compact=True):
        table.add_row(*row)
    return table


def _footer(report: Report) -> list[str]:
    lines = ["values: mean ± std over seeds (recall in %); 95% CI: bootstrap over queries (and seeds when several); "
             "bold = best",
             *report.notes]
    if report.reference_source:
        lines.append(f"paper: {report.reference_source}")
    return lines


def _csv(report: Report) -> str:
    """Raw numbers (fractions, not percent), one row per ablation row: for spreadsheets and plots."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    switch_cols = list(report.rows[0].switches) if report.rows else []
    heads = ["row", "baseline", *switch_cols, "seeds", "planned_seeds"]
    for m in report.metrics:
        heads += [f"{m}_mean", f"{m}_std", f"{m}_ci_low", f"{m}_ci_high", f"{m}_delta"]
    heads += ["p_value", "p_holm", "test"]
    heads += [f"paper_{metric_name(m)[1]}" for m in report.metrics]
    heads += ["time_per_run_s", "params"]
    w.writerow(heads)
    for r in report.rows:
        row: list[Any] = [r.name, int(r.name == report.baseline), *[_csv_val(v) for v in r.switches.values()],
                          r.seeds, r.planned_seeds]
        for m in report.metrics:
            c = r.cells[m]
            row += [_f(c.mean), _f(c.std), _f(c.ci[0]), _f(c.ci[1]), _f(c.delta)]
        row += [_f(r.p_value), _f(r.p_adjusted), r.test]
        row += [_f(r.reference.get(metric_name(m)[1])) for m in report.metrics]
        row += [_f(r.train_s), r.params if r.params is not None else ""]
        w.writerow(row)
    return buf.getvalue()


def _csv_val(v: bool | str) -> Any:
    return int(v) if isinstance(v, bool) else v


def _f(x: float | None) -> str:
    return "" if x is None or not math.isfinite(x) else repr(float(x))
