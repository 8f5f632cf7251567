"""`i2ploc tune run NAME ...` (search) and `i2ploc tune best NAME [--write-row ROW]` (results)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from orchestrator.cli.common import (
    DevicesOpt,
    QuietOpt,
    SetOpt,
    group,
    load_checked,
    on_interrupt,
    print_error,
    quiet_logging,
    same_command,
)
from orchestrator.errors import UserError
from orchestrator.log import console, stdout_console

if TYPE_CHECKING:
    from orchestrator import tune as tn

MAX_ROWS = 15  # trials shown in the live view (the latest ones; the best is always in the header)

app = group(help=(
    "Tune a study's `tune` block with Optuna (pruned, resumable).\n\n"
    "i2ploc tune run NAME [--n-trials N] [--timeout S] [--workers N] [--devices ...] [--storage URL]: run or "
    "continue the search.\n\n"
    "i2ploc tune best NAME [--write-row ROW]: the best parameters (optionally as a new row of the study file)."))

StorageOpt = Annotated[str | None, typer.Option("--storage", help="Optuna storage URL (default: journal file "
                                                "under mlruns/queue; postgresql://... across machines).")]


@app.command("run")
def run(
    name: Annotated[str, typer.Argument(metavar="NAME", help="Study name (studies/NAME.yaml) or path to a study file.")],
    n_trials: Annotated[int | None, typer.Option("--n-trials", min=1, help="Trials per tuned row.")] = None,
    timeout: Annotated[float | None, typer.Option("--timeout", min=1, help="Seconds per tuned row.")] = None,
    workers: Annotated[int, typer.Option("--workers", "-w", min=1, help="Local worker processes.")] = 1,
    devices: DevicesOpt = None,
    storage: StorageOpt = None,
    row: Annotated[str | None, typer.Option("--row", help="Tune only this row.")] = None,
    set_: SetOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Run (or continue) the search of study NAME.

    --set changes the rows' base config under the search space (not a key the space samples): a
    search of its own (Optuna study tune:NAME:ROW+set:<digest>), recorded on the tune parent run.
    """
    from orchestrator import tune as tn
    from orchestrator.preflight import preflight_tune

    study = load_checked(name, set_=set_)
    tn.targets(study, row=row)  # a --set on a sampled key, a bad --row: named before the data checks
    quiet_logging(quiet)
    preflight_tune(study, row=row)
    on_interrupt(same_command())
    latest: list[tn.TuneSnapshot] = []

    def update(snap: tn.TuneSnapshot) -> None:
        latest[:] = [snap]

    live = None if quiet or not console.is_terminal else Live(
        console=console, refresh_per_second=2, transient=False,
        # drawn at every refresh, not only on updates: the clock moves between trial events
        get_renderable=lambda: render_snapshot(latest[-1]) if latest else Text(f"{study.name}: starting"))
    try:
        if live:
            live.start()
        results = tn.run_tune(study, row=row, n_trials=n_trials, timeout_s=timeout, workers=workers,
                              devices=devices, storage=storage,
                              on_update=update if live else None)
    finally:
        if live:
            live.stop()
    for r in results:
        stdout_console.print(result_line(r), highlight=False)
    failed = [r.name for r in results if r.complete == 0 and r.failed > 0]
    if failed:  # every trial of a row failed: the search did not run
        print_error(f"tune {study.name}: every trial of {', '.join(failed)} failed (see the trials' runs in "
                    f"MLflow, or -v)")
        raise typer.Exit(code=1)


@app.command("best")
def best(
    name: Annotated[str, typer.Argument(metavar="NAME", help="Study name or path.")],
    write_row: Annotated[str | None, typer.Option("--write-row", help="Add the best parameters as this row.")] = None,
    row: Annotated[str | None, typer.Option("--row", help="The tuned row (needed when several are tuned).")] = None,
    storage: StorageOpt = None,
    set_: SetOpt = None,
) -> None:
    """Print the best parameters; --write-row adds them to the study file as a named row.

    With the --set of a `tune run --set ...`: that search's best (a written row includes the --set).
    """
    from orchestrator import tune as tn

    study = load_checked(name, set_=set_)
    found = tn.best_params(study, row=row, storage=storage)
    for b in found:
        stdout_console.print(best_table(b))
    if write_row:
        if len(found) != 1:
            raise UserError(f"--write-row: {len(found)} tuned rows ({', '.join(b.row for b in found)}); pick one with --row")
        path = tn.write_row(study, row=write_row, best=found[0])
        stdout_console.print(f"added row {write_row!r} to {path}; `i2ploc study run {study.name}` repeats it over "
                             f"the reporting seeds {study.spec.seeds}", highlight=False)


# --------------------------------------------------------------------------- rendering (pure)
def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def render_snapshot(s: tn.TuneSnapshot) -> Group:
    budget = f"{s.used}/{s.n_trials}" if s.n_trials else f"{s.used}"
    best = (f"best so far: {s.best_value:.4f} (trial {s.best_number})" if s.best_value is not None
            else "best so far: -")
    head = Text(f"{s.name}   trials {budget}   {best}   {time.time() - s.started:.0f} s", style="bold")
    table = Table(expand=False, show_edge=False)
    keys = list(dict.fromkeys(k for t in s.trials for k in t.params))
    for col in ("#", "state", *[k.split(".")[-1] for k in keys], "epoch", "value"):
        table.add_column(col, justify="right" if col not in ("state",) else "left")
    style = {"COMPLETE": "green", "PRUNED": "yellow", "FAIL": "red", "RUNNING": "cyan"}
    for t in s.trials[-MAX_ROWS:]:
        mark = "bold" if t.number == s.best_number else ""
        table.add_row(str(t.number), Text(t.state, style=style.get(t.state, "dim")),
                      *[_fmt(t.params.get(k, "")) for k in keys], f"{t.epoch}/{s.steps}",
                      "" if t.value is None else f"{t.value:.4f}", style=mark)
    return Group(head, table)


def result_line(r: tn.TuneResult) -> str:
    best = "no completed trial" if r.best_value is None else (
        f"best {r.best_value:.4f} (trial {r.best_number}: "
        + ", ".join(f"{k}={_fmt(v)}" for k, v in r.best_params.items()) + ")")
    default = "" if r.default_value is None else f"; defaults {r.default_value:.4f}"
    return (f"{r.name}: {r.budget_used} trials ({r.complete} complete, {r.pruned} pruned, {r.failed} failed); "
            f"{best}{default}; epochs run {r.epochs_run} of {r.epochs_full} (pruning saved {r.epochs_saved}); "
            f"{r.wall_s:.0f} s; MLflow parent run {r.parent_run_id}")


def best_table(b: tn.Best) -> Table:
    t = Table(title=f"{b.name}: best trial {b.number} of {b.trials}, value {b.value:.4f}"
              + ("" if b.default_value is None else f" (defaults: {b.default_value:.4f})"))
    t.add_column("key")
    t.add_column("value", justify="right")
    for k, v in b.params.items():
        t.add_row(k, _fmt(v))
    return t
