"""`i2ploc model ...`: inspect the model family."""

from __future__ import annotations

import typer

app = typer.Typer(help="Inspect the model family (parameters, tokens, descriptor sizes).", no_args_is_help=True)
