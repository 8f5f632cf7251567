"""The table model as rich / Markdown / LaTeX / CSV / JSON, and the inputs of the per-study plots.

Every cell is traceable: CSV and JSON have the run ids of each row, Markdown and LaTeX list them
in a footnote block under the table (with each run's seed and selected epoch). LaTeX is a compact
booktabs table by default (switch ticks, R@1 / R@5 / R@20 / max F1 with intervals, Delta, p) that
fits a paper column; `latex="full"` gives every column. The rich table fits the terminal: columns
that do not fit are left out, in a fixed order, and a line under the table names them.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from orchestrator import stats
from orchestrator.report.compute import ALPHA, Report, RowReport, RunResult
from orchestrator.report.metrics import parse_metric

Format = Literal["rich", "md", "latex", "csv", "json"]
FORMATS: tuple[str, ...] = ("rich", "md", "latex", "csv", "json")
LatexStyle = Literal["compact", "full"]
LATEX_STYLES: tuple[str, ...] = ("compact", "full")
# the test column: short names of stats' tests
_TEST_LABEL = {stats.PAIRED_T: "paired", stats.WELCH_T: "Welch", stats.MCNEMAR_QUERIES: "query-level"}
DELTA_CI = "Δ 95% CI"
_SHORT = {"recall@1": "R@1", "recall@5": "R@5", "recall@10": "R@10", "recall@15": "R@15", "recall@20": "R@20",
          "max_f1": "max F1", "ap": "AP"}


def metric_name(metric: str) -> tuple[str, str]:
    """"test/recall@1" -> ("test", "recall@1"); a bare name means the test split."""
    m = parse_metric(metric)
    return m.split, m.name.split("/", 1)[1]


def short(metric: str) -> str:
    m = parse_metric(metric)
    label = _SHORT.get(m.base, m.base)
    prefix = "val " if m.split == "val" else ""
    return prefix + ("3D→2D " if m.direction == "3d2d" else "") + label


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


# --------------------------------------------------------------------------- cells
def _scale(metric: str) -> tuple[float, int]:
    """Display factor and decimals: recall in percent (as papers print it), F1 / AP as fractions."""
    return (100.0, 1) if parse_metric(metric).base.startswith("recall@") else (1.0, 3)


def _num(x: float | None, metric: str, *, signed: bool = False) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    f, d = _scale(metric)
    return f"{x * f:+.{d}f}" if signed else f"{x * f:.{d}f}"


def _p(p: float | None) -> str:
    if p is None or not math.isfinite(p):
        return ""
    return f"{p:.3f}" if p >= 0.001 else "<0.001"


def _epochs(r: RowReport) -> str:
    return ",".join("?" if e is None else str(e) for e in r.epochs)


def _detail_metrics(report: Report, *, compact: bool) -> list[str]:
    """Metrics shown with their interval and paper value: all, or (compact, for a terminal) the first."""
    return list(report.metrics[:1]) if compact else list(report.metrics)


def _headers(report: Report, *, compact: bool = False) -> list[str]:
    switch_cols = list(report.rows[0].switches) if report.rows else []
    detail = _detail_metrics(report, compact=compact)
    heads = ["row", *switch_cols, "seeds", "epoch"]
    for m in report.metrics:
        heads.append(short(m))
        if m in detail:
            heads.append("95% CI")
    if report.baseline is not None and report.compared_metric:
        heads += [f"Δ{short(report.compared_metric)}", DELTA_CI, "p (Holm)", "test"]
    if report.reference_source:
        heads += [f"paper {short(m)}" for m in detail]
    heads += ["time/run", "params", "marks"]
    return heads


def _interval(ci: tuple[float, float], metric: str, *, signed: bool = False) -> str:
    if not all(math.isfinite(x) for x in ci):
        return ""
    return f"[{_num(ci[0], metric, signed=signed)}, {_num(ci[1], metric, signed=signed)}]"


def _p_cell(r: RowReport) -> str:
    """The module test's Holm p with its star; a query-level p only labelled as such ('q'), never starred."""
    if r.p_adjusted is not None:
        return _p(r.p_adjusted) + ("*" if r.p_adjusted < ALPHA else "")
    if r.query_p is not None:
        return f"q {_p(r.query_p)}"
    return ""


def _text_rows(report: Report, *, bold: Any, check: tuple[str, str], compact: bool = False) -> list[list[str]]:
    detail = _detail_metrics(report, compact=compact)
    out = []
    compared = report.compared_metric
    for r in report.rows:
        name = r.name + (" †" if r.flagged else "") + (" (baseline)" if r.name == report.baseline else "")
        cells = [name]
        cells += [(check[0] if v else check[1]) if isinstance(v, bool) else str(v) for v in r.switches.values()]
        cells += [f"{r.seeds}/{r.planned_seeds}", _epochs(r)]
        for m in report.metrics:
            c = r.cells[m]
            value = "–" if c.n == 0 else _num(c.mean, m) + (f" ± {_num(c.std, m)}" if math.isfinite(c.std) else "")
            cells.append(bold(value) if c.best else value)
            if m in detail:
                cells.append(_interval(c.ci, m) if c.n else "")
        if report.baseline is not None and compared:
            c = r.cells[compared]
            cells.append(_num(c.delta, compared, signed=True) if c.delta is not None else "")
            cells.append(_interval(r.delta_ci, compared, signed=True))
            cells.append(_p_cell(r))
            cells.append(_TEST_LABEL.get(r.test, r.test))
        if report.reference_source:
            for m in detail:
                v = r.reference.get(parse_metric(m).base)
                # references are stored as printed (recall already in percent)
                cells.append("" if v is None else f"{v:.2f}")
        cells.append(_duration(r.train_s))
        cells.append(f"{r.params / 1e6:.2f} M" if r.params else "-")
        cells.append(" ".join(r.marks))
        out.append(cells)
    return out


def _duration(s: float | None) -> str:
    if s is None:
        return ""
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def _title(report: Report) -> str:
    return report.study + (f" ({report.scope})" if report.scope else "") + (
        f": {report.description}" if report.description else "")


def _footer(report: Report) -> list[str]:
    lines = ["values: mean ± std over seeds (recall in %); 95% CI: over training seeds (t-like pivot, df = seeds - 1) "
             "and the test queries (bootstrap moments, the same queries for every seed); bold = best; "
             "epoch: the validation-selected checkpoint's epoch per seed",
             *report.notes]
    if report.reference_source:
        lines.append(f"paper: {report.reference_source}")
    return lines


def _run_lines(report: Report) -> list[str]:
    """One line per row: its MLflow run ids with seed and selected epoch (every cell traceable)."""
    lines = []
    for r in report.rows:
        runs = ", ".join(f"{rid} (seed {s}, epoch {'?' if e is None else e})"
                         for rid, s, e in zip(r.run_ids, r.run_seeds, r.epochs, strict=True))
        lines.append(f"{r.name}: {runs or 'no finished run'}")
    return lines


# --------------------------------------------------------------------------- formats
def render(report: Report, *, fmt: Format, latex: LatexStyle = "compact", width: int | None = None) -> Any:
    """rich -> a rich Table (print it with a console; `width`: the terminal's, columns that do not fit are
    left out and named); md / latex / csv / json -> a string."""
    if fmt == "csv":
        return _csv([report])
    if fmt == "json":
        return _json([report])
    if fmt == "md":
        return _markdown(report)
    if fmt == "latex":
        return _latex(report, style=latex)
    if fmt == "rich":
        return _rich(report, width=width)
    raise ValueError(f"fmt must be one of {FORMATS}, got {fmt=}")


def render_many(reports: Sequence[Report], *, fmt: Format, latex: LatexStyle = "compact",
                width: int | None = None) -> Any:
    """Several tables (e.g. one per test sequence): one CSV with a scope column, one JSON list, else one after
    the other."""
    if fmt == "csv":
        return _csv(reports)
    if fmt == "json":
        return _json(reports)
    if fmt == "rich":
        from rich.console import Group

        return Group(*(_rich(r, width=width) for r in reports))
    return "\n".join(render(r, fmt=fmt, latex=latex) for r in reports)


def _markdown(report: Report) -> str:
    heads = _headers(report)
    rows = _text_rows(report, bold=lambda s: f"**{s}**", check=("✓", ""))
    lines = [f"### {_title(report)}", "",
             "| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in rows]
    lines.append("")
    lines += [f"- {n}" for n in _footer(report)]
    lines += ["", "Runs (MLflow run ids):", ""]
    lines += [f"- {line}" for line in _run_lines(report)]
    return "\n".join(lines) + "\n"


def _latex(report: Report, *, style: LatexStyle = "compact") -> str:
    if style not in LATEX_STYLES:
        raise ValueError(f"latex style must be one of {LATEX_STYLES}, got {style=}")
    esc = _latex_escape
    # sentinels survive escaping and become LaTeX commands afterwards
    if style == "full":
        heads = _headers(report)
        rows = _text_rows(report, bold=lambda s: "\x00B" + s + "\x00E", check=("\x00C", ""))
        caption = f"{_title(report)}. " + " ".join(_footer(report))
    else:
        heads, rows = _compact(report)
        caption = (f"{_title(report)}. Mean over seeds with its 95% interval (recall in %). "
                   + " ".join(report.notes))
    lines = ["\\begin{table}[t]", "\\centering", "\\small",
             "\\begin{tabular}{l" + "c" * (len(heads) - 1) + "}", "\\toprule",
             " & ".join(esc(h) for h in heads) + " \\\\", "\\midrule"]
    for row in rows:
        cells = (esc(c).replace("\x00B", "\\textbf{").replace("\x00E", "}").replace("\x00C", "\\checkmark")
                 for c in row)
        # a compact cell's second line (its interval): \shortstack is core LaTeX (no package needed)
        cells = ("\\shortstack{" + c.replace("\x00N", "\\\\ \\scriptsize ") + "}" if "\x00N" in c else c
                 for c in cells)
        lines.append(" & ".join(cells) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}",
              "\\caption{" + esc(caption) + "}",
              "\\par\\smallskip\\footnotesize MLflow runs: "
              + "; ".join(esc(line) for line in _run_lines(report)),
              "\\end{table}"]
    return "\n".join(lines) + "\n"


def _compact(report: Report) -> tuple[list[str], list[list[str]]]:
    """The paper-width table: row, switch ticks, each metric's mean over its interval (one cell, two lines),
    Delta over its interval, p; \\x00N separates a cell's two lines."""
    switch_cols = list(report.rows[0].switches) if report.rows else []
    heads = ["", *switch_cols, *(short(m) for m in report.metrics)]
    compared = report.compared_metric
    with_delta = report.baseline is not None and compared is not None
    if with_delta:
        heads += [f"Δ{short(compared)}", "p"]
    rows = []
    for r in report.rows:
        cells = [r.name + (" †" if r.flagged else "")]
        cells += [("\x00C" if v else "") if isinstance(v, bool) else str(v) for v in r.switches.values()]
        for m in report.metrics:
            c = r.cells[m]
            value = "–" if c.n == 0 else _num(c.mean, m)
            value = "\x00B" + value + "\x00E" if c.best else value
            ci = _interval(c.ci, m) if c.n else ""
            cells.append(value + ("\x00N" + ci if ci else ""))
        if with_delta:
            c = r.cells[compared]
            ci = _interval(r.delta_ci, compared, signed=True)
            cells.append((_num(c.delta, compared, signed=True) if c.delta is not None else "") + ("\x00N" + ci if ci else ""))
            cells.append(_p_cell(r))
        rows.append(cells)
    return heads, rows


def _latex_escape(s: str) -> str:
    for a, b in (("\\", "\\textbackslash{}"), ("&", "\\&"), ("%", "\\%"), ("_", "\\_"), ("#", "\\#"),
                 ("±", "$\\pm$"), ("Δ", "$\\Delta$"), ("†", "$^\\dagger$"), ("–", "--"), ("<", "$<$"),
                 ("→", "$\\to$")):
        s = s.replace(a, b)
    return s


# The rich table's columns in the order they are left out when the terminal is too narrow (the row name, the
# seeds, the first metric, Delta with its interval and p always stay).
_DROP_ORDER = ("params", "time/run", "paper", "epoch", "marks", "other metrics", "test", "95% CI", "switches")


def _rich(report: Report, *, width: int | None = None) -> Any:
    from rich.console import Group
    from rich.markup import escape
    from rich.table import Table
    from rich.text import Text

    heads = _headers(report, compact=True)
    rows = _text_rows(report, bold=lambda s: "\x00B" + s + "\x00E", check=("✓", ""), compact=True)
    groups = _rich_groups(report, heads)
    keep = list(range(len(heads)))
    dropped: list[str] = []

    # In a narrow terminal cells wrap at spaces ("37.1 ±" / "1.8"), never inside a number: every column is at
    # least as wide as its longest word (a p-value, an interval bound, the header's).
    min_width = [max((len(w) for text in (heads[i], *(row[i] for row in rows))
                      for w in text.replace("\x00B", "").replace("\x00E", "").split()), default=1)
                 for i in range(len(heads))]

    def needed() -> int:  # the narrowest the table can be: each column, its padding (2) and a rule (1), one more rule
        return sum(min_width[i] + 3 for i in keep) + 1

    def plain(text: str) -> str:
        return text.replace("\x00B", "").replace("\x00E", "")

    natural = [max(len(plain(t)) for t in (heads[i], *(row[i] for row in rows))) for i in range(len(heads))]

    def fixed_widths() -> dict[int, int]:
        """Widths that fit `width` exactly when the natural ones do not: every column its longest word, then
        the space left given out column by column up to each one's natural width (rich's own collapse can
        squeeze a column below its longest word and cut the table at the terminal's edge)."""
        if width is None or sum(natural[i] + 3 for i in keep) + 1 <= width:
            return {}
        out = {i: min_width[i] for i in keep}
        spare = width - needed()
        for i in keep:
            extra = min(spare, natural[i] - out[i])
            out[i] += extra
            spare -= extra
        return out

    def build(caption: str) -> Any:
        table = Table(title=_title(report).replace(": ", " — ", 1), caption=caption, caption_justify="left")
        widths = fixed_widths()
        for i in keep:
            table.add_column(heads[i], justify="left" if i == 0 else "right", min_width=min_width[i],
                             width=widths.get(i))
        for row in rows:
            # "[12.1, 15.3]" and row names are text, not markup: escape first, then bold the sentinels
            table.add_row(*(escape(row[i]).replace("\x00B", "[bold]").replace("\x00E", "[/bold]") for i in keep))
        return table

    if width is not None:
        for group in _DROP_ORDER:
            if needed() <= width:
                break
            cols = [i for i in groups.get(group, []) if i in keep]
            keep = [i for i in keep if i not in cols]
            dropped += [heads[i] for i in cols]
    caption = "\n".join(_footer(report))
    table = build(caption)
    if not dropped:
        return table
    note = Text(f"left out to fit {width} columns: {', '.join(dict.fromkeys(dropped))} "
                "(a wider terminal, or --format md / csv / json, shows every column)", style="dim")
    return Group(table, note)


def _rich_groups(report: Report, heads: list[str]) -> dict[str, list[int]]:
    """Column indices of each droppable group of the compact (terminal) headers."""
    switches = len(report.rows[0].switches) if report.rows else 0
    first = short(report.compared_metric) if report.compared_metric else None
    groups: dict[str, list[int]] = {"switches": list(range(1, 1 + switches))}
    ci_of_first = None
    for i, h in enumerate(heads):
        if h in ("params", "time/run", "epoch", "test", "marks"):
            groups.setdefault(h, []).append(i)
        elif h.startswith("paper "):
            groups.setdefault("paper", []).append(i)
        elif h == "95% CI" and ci_of_first is None:
            ci_of_first = i
            groups["95% CI"] = [i]
    metric_cols = [i for i, h in enumerate(heads) if i > switches + 2 and h in {short(m) for m in report.metrics}]
    groups["other metrics"] = [i for i in metric_cols if heads[i] != first]
    return groups


def _json(reports: Sequence[Report]) -> str:
    """Every table as plain data (fractions, not percent; NaN as null), for scripts: one object per table."""
    def num(x: float | None) -> float | None:
        return None if x is None or not math.isfinite(x) else float(x)

    out = []
    for report in reports:
        d = report.design
        out.append({
            "study": report.study, "scope": report.scope, "description": report.description,
            "baseline": report.baseline, "metrics": list(report.metrics), "compared_metric": report.compared_metric,
            "no_positive": report.no_positive, "f1_definition": report.f1_definition,
            "reference_source": report.reference_source, "notes": list(report.notes),
            "design": None if d is None else {"seed_sd": num(d.seed_sd), "seed_sd_df": d.sd_df, "seeds": d.seeds,
                                              "comparisons": d.comparisons, "mde": num(d.mde), "power": 0.8},
            "rows": [{
                "row": r.name, "baseline": r.name == report.baseline, "switches": dict(r.switches),
                "seeds": r.seeds, "planned_seeds": r.planned_seeds, "run_seeds": list(r.run_seeds),
                "run_ids": list(r.run_ids), "selected_epochs": list(r.epochs),
                "cells": {m: {"n": c.n, "mean": num(c.mean), "std": num(c.std), "ci": [num(c.ci[0]), num(c.ci[1])],
                              "delta": num(c.delta), "best": c.best} for m, c in r.cells.items()},
                "delta_ci": [num(r.delta_ci[0]), num(r.delta_ci[1])], "p_value": num(r.p_value),
                "p_holm": num(r.p_adjusted), "test": r.test, "query_level_p": num(r.query_p),
                "reference": dict(r.reference), "time_per_run_s": num(r.train_s), "params": r.params,
                "marks": list(r.marks),
            } for r in report.rows],
        })
    return json.dumps(out, indent=2, ensure_ascii=False) + "\n"


def _csv(reports: Sequence[Report]) -> str:
    """Raw numbers (fractions, not percent), one row per ablation row (and scope): for spreadsheets and plots.

    Metric columns are named by the metric's base name when several scopes share one CSV.
    """
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    first = reports[0] if reports else None
    switch_cols = list(first.rows[0].switches) if first and first.rows else []
    several = len(reports) > 1

    def col(m: str) -> str:
        return parse_metric(m).base if several else m

    heads = ["scope", "row", "baseline", *switch_cols, "seeds", "planned_seeds", "selected_epochs"]
    for m in first.metrics if first else ():
        heads += [f"{col(m)}_mean", f"{col(m)}_std", f"{col(m)}_ci_low", f"{col(m)}_ci_high", f"{col(m)}_delta"]
    heads += ["compared_metric", "delta_ci_low", "delta_ci_high", "p_value", "p_holm", "test", "query_level_p"]
    heads += [f"paper_{parse_metric(m).base}" for m in (first.metrics if first else ())]
    heads += ["time_per_run_s", "params", "marks", "run_ids"]
    w.writerow(heads)
    for report in reports:
        for r in report.rows:
            row: list[Any] = [report.scope, r.name, int(r.name == report.baseline),
                              *[_csv_val(v) for v in r.switches.values()], r.seeds, r.planned_seeds,
                              " ".join("" if e is None else str(e) for e in r.epochs)]
            for m in report.metrics:
                c = r.cells[m]
                row += [_f(c.mean), _f(c.std), _f(c.ci[0]), _f(c.ci[1]), _f(c.delta)]
            row += [report.compared_metric or "", _f(r.delta_ci[0]), _f(r.delta_ci[1]), _f(r.p_value),
                    _f(r.p_adjusted), r.test, _f(r.query_p)]
            row += [_f(r.reference.get(parse_metric(m).base)) for m in report.metrics]
            row += [_f(r.train_s), r.params if r.params is not None else "", " ".join(r.marks), " ".join(r.run_ids)]
            w.writerow(row)
    return buf.getvalue()


def _csv_val(v: bool | str) -> Any:
    return int(v) if isinstance(v, bool) else v


def _f(x: float | None) -> str:
    return "" if x is None or not math.isfinite(x) else repr(float(x))
