"""Options and helpers shared by every command group."""

from __future__ import annotations

from typing import Annotated

import click
import typer
from rich.markup import escape

from orchestrator.log import console, setup_logging

CLICK_USAGE_ERRORS = (click.exceptions.UsageError,)
CLICK_ABORT = click.exceptions.Abort

PresetOpt = Annotated[str, typer.Option("--preset", "-p", help="Model/training preset: paper, small or tiny.")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a config value, e.g. --set loss.euc_weight=0.5 (repeatable)."),
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars; warnings and errors only.")]


def global_options(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging.")] = False,
) -> None:
    setup_logging(verbose=verbose)


def print_error(message: str) -> None:
    # One line, no traceback: the message itself names the file, key or value at fault.
    console.print(f"[bold red]error:[/] {escape(message)}", markup=True, highlight=False, soft_wrap=True)
