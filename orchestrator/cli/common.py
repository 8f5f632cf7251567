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
from typing import Annotated, Any

import typer
from rich.markup import escape

from orchestrator.log import console, setup_logging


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
