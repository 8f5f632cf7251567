"""`i2ploc report NAME`: the study's paper-style table (terminal, Markdown, LaTeX or CSV)."""

from __future__ import annotations

import re
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from orchestrator.cli.common import QuietOpt, SetOpt, load_checked, print_report, quiet_logging, run_command
from orchestrator.errors import UserError
from orchestrator.log import stdout_console


class ReportFormat(StrEnum):  # orchestrator.report.FORMATS (a test keeps the two equal)
    rich = "rich"
    md = "md"
    latex = "latex"
    csv = "csv"
    json = "json"


class LatexStyle(StrEnum):  # orchestrator.report.LATEX_STYLES
    compact = "compact"  # booktabs, paper width: switches, R@1/R@5/R@20/max F1 with intervals, Delta, p
    full = "full"  # every column of the Markdown table


class ReportBy(StrEnum):
    row = "row"  # one table over all test queries
    sequence = "sequence"  # one table per test sequence (test/SEQ/... metrics)


# The metric names a report column takes: recall@N (or MLflow's spelling recall_at_N), max_f1, ap,
# optionally of one test sequence (SEQ/...) and for the 3D->2D direction. Whether the runs logged
# it is checked by the report (orchestrator.report.metrics), with the known names.
_METRIC = re.compile(r"([A-Za-z0-9_.-]+/)?(3d2d/)?(recall(@|_at_)[1-9][0-9]*|max_f1|ap)")
_BASES = ("recall@1", "recall@5", "recall@10", "recall@20", "max_f1", "ap")


def metric_column(metric: str) -> str:
    """`--metric` as the report names it ("val/recall_at_5" -> "val/recall@5"); UserError when unknown."""
    from orchestrator.util import suggest

    split, sep, name = metric.removeprefix("best/").partition("/")  # best/val/X: MLflow's name of val/X
    if not sep:
        split, name = "test", metric
    if split not in ("val", "test") or not _METRIC.fullmatch(name):
        raise UserError(f"--metric {metric!r}: expected SPLIT/NAME with SPLIT val or test and NAME recall@N, "
                        "max_f1 or ap (3d2d/... for the reverse direction), e.g. test/recall@1"
                        + suggest(name.rpartition("/")[2].replace("_at_", "@"), _BASES))
    return f"{split}/{name.replace('_at_', '@')}"


def report(
    name: Annotated[str, typer.Argument(metavar="NAME", help="Study name (studies/NAME.yaml) or path to a study file.")],
    metric: Annotated[list[str] | None, typer.Option(
        "--metric", "-m", help="Metric column (repeatable), e.g. test/recall@1 or val/max_f1 "
                               "(default: test/recall@1, @5, @20 and test/max_f1).")] = None,
    fmt: Annotated[ReportFormat, typer.Option("--format", "-f", help="Output format.")] = ReportFormat.rich,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Write to this file instead of the terminal.")] = None,
    quiet: QuietOpt = False,
    by: Annotated[ReportBy, typer.Option("--by", help="row: one table; sequence: one table per test sequence "
                                         "(urban and highway apart, as the paper's Tab. 2).")] = ReportBy.row,
    set_: SetOpt = None,
    latex: Annotated[LatexStyle, typer.Option("--latex", help="LaTeX table: compact (paper width) or full "
                                              "(every column).")] = LatexStyle.compact,
) -> None:
    """The ablation table of a study: mean ± std over seeds, 95% intervals, Δ with its interval and test vs the baseline."""
    from orchestrator import report as rp

    quiet_logging(quiet)
    metrics = tuple(metric_column(m) for m in metric or ()) or None  # None: the default columns
    if out is not None:
        if fmt is ReportFormat.rich:
            raise UserError("--out needs --format md, latex, csv or json (rich is for the terminal)")
        from orchestrator.preflight import check_output_file

        check_output_file(out, what="--out")
    study = load_checked(name, set_=set_)  # the runs of `study run NAME --set ...` need the same --set
    if study.spec.seed_rule is not None:  # a seed rule: the seeds its rounds have reached so far
        from orchestrator.rounds import current_study

        study = current_study(study)
    tables = rp.build_reports(study, metrics=metrics, by=by.value)
    if not any(r.seeds for t in tables for r in t.rows):
        from orchestrator.launch import finished_hashes

        other = finished_hashes(study) - {r.config_hash for r in study.runs} - {""}
        hint = (f"; {len(other)} finished runs of experiment {study.name!r} have other config hashes (the study "
                "file or the config schema changed since)" if other else "")
        raise UserError(f"study {study.name!r} has no finished runs for its current configs{hint} "
                        f"(run `{run_command(name, set_=set_)}`)")
    if fmt is ReportFormat.rich:
        print_report(*tables)
        return
    text = rp.render_many(tables, fmt=fmt.value, latex=latex.value)  # type: ignore[arg-type]
    if out is None:
        stdout_console.out(text, end="", highlight=False)
        return
    write_text(out, text)
    stdout_console.print(f"wrote {out}")


def write_text(path: Path, text: str) -> None:
    """Replace `path` with `text` at once (nothing half-written); UserError when it cannot be written."""
    from orchestrator.util import atomic_write

    try:
        atomic_write(path, text)
    except OSError as err:
        raise UserError(f"--out {path}: cannot write ({err.strerror or type(err).__name__})") from None
