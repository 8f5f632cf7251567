"""`i2ploc model ...`: inspect the model family."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer
from rich.table import Table

from models.config import ModelConfig
from orchestrator.cli.common import Preset, PresetOpt, SetOpt, group
from orchestrator.errors import UserError
from orchestrator.log import stdout_console

app = group(help="Inspect the model family (parameters, tokens, descriptor sizes).")

_SALIENCY_LABELS = {
    "image_encoder": "image ViT",
    "image_aggregator": "image NetVLAD",
    "point_encoder": "point encoder",
    "point_aggregator": "point NetVLAD",
}
_LIP_ENCODERS = {"resnet50": "ResNet-50", "resnet18": "ResNet-18 (CPU stand-in)"}


def module_labels(model: ModelConfig) -> dict[str, str]:
    """What each counted module of `model.family` is (METHOD.md section 8), for the summary's rows."""
    if model.family == "ae_spherical":
        return {"image_encoder": "image SphereResNet-18 + SE", "image_aggregator": "image NetVLAD",
                "point_encoder": "point PointNetVLAD (STNs, PointNet, SE)", "point_aggregator": "point NetVLAD-Loupe"}
    if model.family == "lip_loc":
        if model.lip_encoder == "vit":
            shape = (model.image_dim, model.image_depth, model.image_heads, model.patch_size)
            encoder = "ViT-S/16" if shape == (384, 12, 6, 16) else (
                f"ViT {model.image_dim}-d x {model.image_depth} /{model.patch_size}")
        else:
            encoder = _LIP_ENCODERS[model.lip_encoder]
        return {"image_encoder": f"image {encoder}", "image_aggregator": "image projection head",
                "point_encoder": f"point range-image {encoder}", "point_aggregator": "point projection head"}
    if model.family == "cattaneo":
        return {"image_encoder": "image VGG16 to conv5_3 (teacher)", "image_aggregator": "image GeM + Linear",
                "point_encoder": "point voxel encoder + sparse 3-D net + ASPP (student)",
                "point_aggregator": "point NetVLAD + Linear + BN"}
    if model.family == "vxp":
        return {"image_encoder": "image ViT (DINO ViT-S/8 layout, teacher)", "image_aggregator": "image GeM + Linear",
                "point_encoder": "point voxel encoder + sparse 3-D net (student)", "point_aggregator": "point GeM + Linear"}
    return dict(_SALIENCY_LABELS)


def summary_table(summary: dict[str, Any], *, preset: str, labels: dict[str, str] | None = None,
                  family: str = "saliencyi2ploc") -> Table:
    """The rich table of a `model_summary` dict (pure: no printing); `labels` name its modules."""
    labels = labels or _SALIENCY_LABELS
    table = Table(title=f"model summary: {family}, preset {preset}")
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
        table.add_row(labels[key], _millions(counts["trainable"]), _millions(counts["total"]), tok, d)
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
    from models.i2ploc import model_summary
    from models.image_tower import CheckpointError
    from orchestrator.config import parse_set_options, resolve_config
    from orchestrator.weights import build_model

    cfg = resolve_config(preset=preset.value, overrides=parse_set_options(set_ or []))
    try:
        model = build_model(cfg.model)
    except CheckpointError as err:
        raise UserError(str(err)) from None
    labels = module_labels(cfg.model)
    result = {"preset": cfg.preset, "family": cfg.model.family, "labels": labels, **model_summary(model)}
    if as_json:
        typer.echo(json.dumps(result, indent=2))
    else:
        stdout_console.print(summary_table(result, preset=cfg.preset, labels=labels, family=cfg.model.family))
