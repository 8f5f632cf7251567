"""Options and helpers shared by every command group.

The same option means the same thing in every command: `-d/--data` a prepared dataset,
`-D/--devices` cpu or GPU indices, `-s/--set` a config override, `-q/--quiet` no progress
output, `-w/--workers` processes. Nothing heavy is imported here: `i2ploc --help` stays fast.
"""

from __future__ import annotations

import json
import os
import shlex
from collections.abc import Sequence
from enum import StrEnum
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from orchestrator.log import console, setup_logging, stdout_console

if TYPE_CHECKING:
    from orchestrator import report as rp
    from orchestrator import study as st


class Preset(StrEnum):  # orchestrator.config.PRESETS (a test keeps the two equal)
    paper = "paper"
    small = "small"
    tiny = "tiny"


PresetOpt = Annotated[Preset, typer.Option("--preset", "-p", help="Model/training preset.")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a config value, e.g. --set loss.euc_weight=0.5 (repeatable)."),
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress output; warnings and errors only.")]
DataOpt = Annotated[str | None, typer.Option("--data", "-d", help="Prepared dataset folder (default: data.path).")]
DevicesOpt = Annotated[str | None, typer.Option(
    "--devices", "-D", help="'cpu' or GPU indices like 0,1 (default: every GPU, else cpu).")]


class Split(StrEnum):
    val = "val"
    test = "test"


# What the process prints when Ctrl-C stops a command (set by the command that knows how to resume).
_interrupt: dict[str, Any] = {"hint": "", "argv": []}


def on_interrupt(resume: str) -> None:
    """The command line that continues what an interrupted command was doing."""
    _interrupt["hint"] = resume


def set_command_line(argv: Sequence[str]) -> None:
    _interrupt["argv"] = list(argv)


def same_command() -> str:
    """The command line being run (studies and tuning resume by running it again)."""
    return shlex.join(["i2ploc", *_interrupt["argv"]])


def interrupted_message() -> str:
    hint = _interrupt["hint"]
    return f"interrupted; resume with `{hint}`" if hint else "interrupted"


def quiet_logging(quiet: bool) -> None:
    """A command's --quiet (keeps `-v` given before the command)."""
    if quiet:
        setup_logging(quiet=True)


def _show_version(value: bool) -> None:
    if value:
        try:
            typer.echo(f"i2ploc {version('i2ploc')}")
        except PackageNotFoundError:  # running from a checkout that was never installed
            typer.echo("i2ploc (not installed)")
        raise typer.Exit()


# The commands that open the tracking store (`data` and `model` never do).
TRACKING_COMMANDS = frozenset({"train", "eval", "study", "report", "demo", "runs", "tune", "ui"})


def global_options(
    ctx: typer.Context,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging, tracebacks included.")] = False,
    show_version: Annotated[bool, typer.Option("--version", callback=_show_version, is_eager=True,
                                               help="Print the version and exit.")] = False,
    system_metrics: Annotated[bool, typer.Option(
        "--system-metrics", help="Log CPU, RAM, disk and GPU use to every MLflow run (MLflow's monitor, system/*).",
    )] = False,
) -> None:
    """Run, track, tune and report ablation studies of SaliencyI2PLoc (image -> LiDAR localization)."""
    setup_logging(verbose=verbose)
    if ctx.invoked_subcommand in TRACKING_COMMANDS and "--help" not in _interrupt["argv"]:
        from orchestrator.uri import check_tracking_uri, tracking_uri

        check_tracking_uri(tracking_uri())  # a URI no store can open: one line before any work
    if system_metrics:  # MLflow's own switch (tracking.system_metrics_enabled): spawned workers inherit it
        os.environ["MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING"] = "true"
    show_help_without_command(ctx)


def show_help_without_command(ctx: typer.Context) -> None:
    """A group called without a sub-command prints its help (exit 0)."""
    if ctx.invoked_subcommand is None:
        typer.echo(ctx.get_help())
        raise typer.Exit()


def group(*, help: str) -> typer.Typer:  # noqa: A002 (typer's name)
    """A command group that prints its help when called without a sub-command."""
    app = typer.Typer(help=help, invoke_without_command=True)
    app.callback()(show_help_without_command)
    return app


# The parameters a synthetic world was generated with, beside its prepared dataset: `i2ploc demo`
# reuses a data/demo only when it is this version's demo world, whether `demo` itself or the
# README's `data synth --out data/demo` made it.
WORLD_STAMP = "demo-world.json"


def world_stamp(*, preset: str, seed: int, layout: dict[str, Any], panorama: str = "rendered") -> str:
    # The keys of the first version's stamp (a data/demo of the same world stays valid); the panorama
    # mode only when it is not the default one.
    extra = {} if panorama == "rendered" else {"panorama": panorama}
    return json.dumps({"preset": preset, "seed": seed, **layout, **extra}, sort_keys=True)


def print_error(message: str) -> None:
    # One line, no traceback: the message itself names the file, key or value at fault.
    line = " ".join(str(message).split())
    console.print(f"[bold red]error:[/] {escape(line)}", markup=True, highlight=False, soft_wrap=True)


# ------------------------------------------------------------------ helpers several commands share
# (here, below the commands, so that a command module imports library code and this module only)


def load_checked(name: str | Path, *, set_: list[str] | None = None) -> st.Study:
    """The study, its file checked first: UTF-8 YAML with no key given twice (names the line); a
    command's `--set key=value` on top of every row (checked in full here, before anything runs)."""
    from orchestrator import preflight
    from orchestrator import study as st
    from orchestrator.config import parse_set_options

    overrides = parse_set_options(set_ or [])  # a malformed --set fails before the file is even read
    preflight.check_study_file(st.study_path(str(name)))
    return st.with_overrides(st.load_study(name), overrides)


def run_command(name: str, *, set_: list[str] | None = None) -> str:
    """The `i2ploc study run` command (shell-quoted) that makes or resumes the runs of NAME with these --set."""
    return shlex.join(["i2ploc", "study", "run", name, *(a for x in set_ or [] for a in ("--set", x))])


def metrics_table(metrics: dict[str, float], *, title: str) -> Table:
    """Rows: split (val / test) x direction; columns: R@N, max F1, AP (`train` and `eval` print it)."""
    table = Table(title=title)
    table.add_column("split")
    cols = ["recall@1", "recall@5", "recall@10", "recall@15", "recall@20", "max_f1", "ap"]
    for c in cols:
        table.add_column(c.replace("recall", "R"), justify="right")
    prefixes = sorted({k.split("/")[0] for k in metrics if "/" in k}, key=lambda p: (p != "val", p))
    for prefix in prefixes:
        for direction, label in (("", "2D->3D"), ("3d2d/", "3D->2D")):
            values = [metrics.get(f"{prefix}/{direction}{c}") for c in cols]
            if all(v is None for v in values):
                continue
            table.add_row(f"{prefix} {label}", *("-" if v is None else f"{100 * v:.1f}" if "recall" in c else f"{v:.3f}"
                                                 for c, v in zip(cols, values, strict=True)))
    return table


def print_report(*tables: rp.Report) -> None:
    """A study's report tables in the terminal (`report` and `demo`)."""
    from rich.console import Console

    from orchestrator import report as rp

    # Piped or redirected (e.g. `make demo | tee`), rich would squeeze the table into 80 columns; COLUMNS, when
    # set, is the width asked for. In a terminal, columns that do not fit are left out and named.
    columns = os.environ.get("COLUMNS", "")
    if stdout_console.is_terminal:
        out = stdout_console
    else:
        out = Console(width=int(columns) if columns.isdigit() and int(columns) > 0 else 220)
    out.print(rp.render_many(tables, fmt="rich", width=out.width))
