"""`i2ploc model ...`: inspect the model family."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer
from rich.table import Table

from orchestrator.cli.common import Preset, PresetOpt, SetOpt, group
from orchestrator.errors import UserError
from orchestrator.log import stdout_console

app = group(help="Inspect the model family (parameters, tokens, descriptor sizes).")

_MODULE_LABELS = {
    "image_encoder": "image ViT",
    "image_aggregator": "image NetVLAD",
    "point_encoder": "point encoder",
    "point_aggregator": "point NetVLAD",
}


def summary_table(summary: dict[str, Any], *, preset: str) -> Table:
    """The rich table of a `model_summary` dict (pure: no printing)."""
    table = Table(title=f"model summary: preset {preset}")
    table.add_column("module")
    table.add_column("trainable", justify="right")
    table.add_column("total", justify="right")
    table.add_column("tokens", justify="right")
    table.add_column("descriptor", justify="right")
    tokens, desc = summary["tokens"], summary["descriptor_dim"]
    grid = "x".join(str(v) for v in summary["image_grid"])
    rows = [
        ("image_encoder", f"{tokens['image']} ({grid})", ""),
        ("image_aggregator", "", str(desc)),
        ("point_encoder", f"{tokens['point']} (k={summary['group_size']})", ""),
        ("point_aggregator", "", str(desc)),
    ]
    for key, tok, d in rows:
        counts = summary["modules"][key]
        table.add_row(_MODULE_LABELS[key], _millions(counts["trainable"]), _millions(counts["total"]), tok, d)
    table.add_section()
    for tower in ("image", "point"):
        counts = summary["towers"][tower]
        table.add_row(f"{tower} tower", _millions(counts["trainable"]), _millions(counts["total"]), "", "")
    total = summary["total"]
    table.add_row("total", _millions(total["trainable"]), _millions(total["total"]), "", "", style="bold")
    return table


def _millions(n: int) -> str:
    # Exact counts are in --json; two decimals in millions is what the paper's table reports.
    return f"{n / 1e6:.2f} M"


@app.command("summary")
def summary(
    preset: PresetOpt = Preset.tiny,
    set_: SetOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON on stdout instead of a table.")] = False,
) -> None:
    """Parameter counts (trainable / total) per module, tokens per tower and descriptor size."""
    from models.i2ploc import build_model, model_summary
    from models.image_tower import CheckpointError
    from orchestrator.config import parse_set_options, resolve_config

    cfg = resolve_config(preset=preset.value, overrides=parse_set_options(set_ or []))
    try:
        model = build_model(cfg.model)
    except CheckpointError as err:
        raise UserError(str(err)) from None
    result = {"preset": cfg.preset, **model_summary(model)}
    if as_json:
        typer.echo(json.dumps(result, indent=2))
    else:
        stdout_console.print(summary_table(result, preset=cfg.preset))
