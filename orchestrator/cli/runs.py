"""`i2ploc runs compare NAME [--rows ...]`: chosen runs of a study side by side, in the terminal.

For users without a browser: the params that differ between the chosen runs and their final
metrics, one column per run. Reads the tracking store through orchestrator.tracking only.
"""

from __future__ import annotations

import fnmatch
import math
import re
from collections.abc import Sequence
from enum import StrEnum
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from orchestrator import tags
from orchestrator.cli.common import group
from orchestrator.errors import UserError
from orchestrator.log import stdout_console

if TYPE_CHECKING:
    from orchestrator import tracking

# Tags the study runner puts on each child run (row x seed).
ROW_TAG, SEED_TAG, HASH_TAG = tags.ROW, tags.SEED, tags.CONFIG_HASH


class Kind(StrEnum):
    """Which runs `runs compare` shows (the i2ploc.kind tag)."""

    train = "train"  # the study's training runs (and runs older than the kind tag)
    eval = "eval"
    trial = "trial"  # tuning trials
    all = "all"


_KIND_TAGS = {Kind.train: tags.TRAIN_KIND, Kind.eval: tags.EVAL_KIND, Kind.trial: tags.TRIAL_KIND}
# Final metrics shown by default: the reported direction (2D->3D) on test, and the selected
# checkpoint's validation values; the per-step curves and the 3D->2D direction only on request.
DEFAULT_METRICS = ("test/recall@*", "test/max_f1", "test/ap", "best/val/recall@*", "best/val/max_f1")
# Metrics where larger is better (the best run is shown bold); anything else is shown plain.
HIGHER_IS_BETTER = ("*recall*", "*max_f1", "*/ap")

app = group(help="Inspect the runs of a study in the terminal.")


def of_kinds(runs: Sequence[tracking.RunSummary], kinds: Sequence[Kind]) -> list[tracking.RunSummary]:
    """The runs of the chosen kinds; a run without a kind tag counts as a training run."""
    if Kind.all in kinds:
        return list(runs)
    wanted = {_KIND_TAGS[k] for k in kinds}
    return [r for r in runs if r.tags.get(tags.KIND, tags.TRAIN_KIND) in wanted]


def select_runs(
    runs: Sequence[tracking.RunSummary], *, rows: Sequence[str] | None, study: str
) -> list[tracking.RunSummary]:
    """The child runs (those with a row tag) of the chosen rows, in (row order, seed) order."""
    children = [r for r in runs if ROW_TAG in r.tags]
    known = list(dict.fromkeys(r.tags[ROW_TAG] for r in children))
    if not children:
        raise UserError(f"study {study!r} has no runs tagged {ROW_TAG!r} yet (run `i2ploc study run {study}`)")
    wanted = list(rows) if rows else known
    missing = [w for w in wanted if w not in known]
    if missing:
        raise UserError(f"--rows: {', '.join(map(repr, missing))} not among the runs of {study!r}; "
                        f"rows with runs: {', '.join(known)}")
    rank = {row: i for i, row in enumerate(wanted)}
    chosen = [r for r in children if r.tags[ROW_TAG] in rank]
    return sorted(chosen, key=lambda r: (rank[r.tags[ROW_TAG]], _seed(r), r.start_s or 0.0))


def differing_params(runs: Sequence[tracking.RunSummary]) -> list[str]:
    """Param keys whose value is not the same in every run (a missing param counts as a value)."""
    keys = sorted({k for r in runs for k in r.params})
    return [k for k in keys if len({r.params.get(k) for r in runs}) > 1]


def metric_keys(runs: Sequence[tracking.RunSummary], *, patterns: Sequence[str]) -> list[str]:
    keys = sorted({k for r in runs for k in r.metrics}, key=_natural)
    return [k for k in keys if any(fnmatch.fnmatchcase(k, p) for p in patterns)]


def _natural(key: str) -> list[str | int]:
    # recall@5 before recall@10
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", key)]


def best_values(runs: Sequence[tracking.RunSummary], keys: Sequence[str]) -> dict[str, float]:
    """{metric: best value} for the higher-is-better metrics."""
    out = {}
    for key in keys:
        if any(fnmatch.fnmatchcase(key, p) for p in HIGHER_IS_BETTER):
            vals = [r.metrics[key] for r in runs if key in r.metrics and not math.isnan(r.metrics[key])]
            if vals:
                out[key] = max(vals)
    return out


def compare_table(runs: Sequence[tracking.RunSummary], *, metrics: Sequence[str], title: str) -> Table:
    """Keys down, runs across: status, differing params, then the chosen final metrics."""
    table = Table(title=title, show_lines=False, header_style="bold")
    table.add_column("", style="cyan", no_wrap=True)
    for r in runs:
        table.add_column(f"{r.tags.get(ROW_TAG, '?')}\nseed {r.tags.get(SEED_TAG, '?')}\n{r.run_id[:8]}", justify="right")
    table.add_row("status", *[r.status for r in runs])
    table.add_row("config hash", *[r.tags.get(HASH_TAG, "-") for r in runs])
    params = differing_params(runs)
    if params:
        table.add_section()
        for key in params:
            table.add_row(key, *[r.params.get(key, "-") for r in runs])
    keys = metric_keys(runs, patterns=metrics)
    best = best_values(runs, keys)
    if keys:
        table.add_section()
        for key in keys:
            cells = []
            for r in runs:
                v = r.metrics.get(key)
                text = "-" if v is None else _fmt(key, v)
                cells.append(f"[bold]{text}[/bold]" if v is not None and len(runs) > 1 and v == best.get(key) else text)
            table.add_row(key, *cells)
    return table


def _fmt(key: str, value: float) -> str:
    if math.isnan(value):
        return "nan"
    if "recall" in key:
        return f"{100 * value:.2f}"  # percent, as in the paper's tables
    return f"{value:.4g}"


def _seed(run: tracking.RunSummary) -> int:
    try:
        return int(run.tags.get(SEED_TAG, "0"))
    except ValueError:
        return 0


def _split_rows(values: Sequence[str] | None) -> list[str] | None:
    if not values:
        return None
    return [v.strip() for item in values for v in item.split(",") if v.strip()]


@app.command("compare")
def compare(
    name: Annotated[str, typer.Argument(metavar="NAME", help="Study name (= MLflow experiment).")],
    rows: Annotated[
        list[str] | None, typer.Option("--rows", "-r", help="Rows to compare (repeatable or comma-separated); default all.")
    ] = None,
    metric: Annotated[
        list[str] | None,
        typer.Option("--metric", "-m", help="Metric key or glob to show (repeatable); default test/recall@*, test/max_f1, test/ap, best/val/recall@*, best/val/max_f1."),
    ] = None,
    kind: Annotated[list[Kind] | None, typer.Option(
        "--kind", "-k", help="Kinds of runs to show (repeatable; default: train, the study's training runs).")] = None,
) -> None:
    """Params that differ between the chosen runs and their final metrics (recall in %)."""
    from orchestrator import tracking

    runs = tracking.find_runs(experiment=name)
    if not runs:
        raise UserError(f"no experiment {name!r} with runs in the tracking store {tracking.tracking_uri()}")
    kinds = kind or [Kind.train]
    shown = of_kinds(runs, kinds)
    if not shown:
        raise UserError(f"study {name!r} has no runs of kind {', '.join(k.value for k in kinds)} "
                        "(--kind all shows every run)")
    chosen = select_runs(shown, rows=_split_rows(rows), study=name)
    table = compare_table(chosen, metrics=metric or DEFAULT_METRICS,
                          title=f"{name}: {len(chosen)} runs (params that differ; final metrics, best bold)")
    stdout_console.print(table)
