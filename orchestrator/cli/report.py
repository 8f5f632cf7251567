"""`i2ploc report NAME`: the study's paper-style table (terminal, Markdown, LaTeX or CSV)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from orchestrator import report as rp
from orchestrator.errors import UserError
from orchestrator.log import stdout_console
from orchestrator.study import DEFAULT_METRICS, load_study


def report(
    name: Annotated[str, typer.Argument(help="Study name (studies/NAME.yaml) or path to a study file.")],
    metric: Annotated[list[str] | None, typer.Option(
        "--metric", "-m", help="Metric column (repeatable), e.g. test/recall@1 or val/max_f1 "
                               f"(default: {', '.join(DEFAULT_METRICS)}).")] = None,
    fmt: Annotated[str, typer.Option("--format", "-f", help="rich | md | latex | csv")] = "rich",
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Write to this file instead of the terminal.")] = None,
) -> None:
    """The ablation table of a study: mean ± std over seeds, 95% intervals, Δ and paired tests vs the baseline."""
    if fmt not in rp.FORMATS:
        raise UserError(f"--format {fmt!r}: choose one of {', '.join(rp.FORMATS)}")
    for m in metric or []:
        split, name_ = rp.metric_name(m)
        if split not in ("val", "test") or not name_:
            raise UserError(f"--metric {m!r}: expected SPLIT/NAME with SPLIT val or test, e.g. test/recall@1")
    study = load_study(name)
    table = rp.build_report(study, metrics=tuple(metric or DEFAULT_METRICS))
    if not any(r.seeds for r in table.rows):
        from orchestrator.study import finished_hashes

        other = finished_hashes(study) - {r.config_hash for r in study.runs} - {""}
        hint = (f"; {len(other)} finished runs of experiment {study.name!r} have other config hashes (the study "
                "file or the config schema changed since)" if other else "")
        raise UserError(f"study {study.name!r} has no finished runs for its current configs{hint} "
                        f"(run `i2ploc study run {name}`)")
    if fmt == "rich":
        if out is not None:
            raise UserError("--out needs --format md, latex or csv (rich is for the terminal)")
        print_report(table)
        return
    text = rp.render(table, fmt=fmt)  # type: ignore[arg-type]
    if out is None:
        stdout_console.out(text, end="", highlight=False)
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, out)
    stdout_console.print(f"wrote {out}")


def print_report(table: rp.Report) -> None:
    # Piped or redirected (e.g. `make demo | tee`), rich would squeeze the table into 80 columns.
    console = stdout_console if stdout_console.is_terminal else Console(width=220)
    console.print(rp.render(table, fmt="rich"))
