from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from orchestrator.cli.main import app, main
from orchestrator.errors import UserError

runner = CliRunner()


def _summary(*args: str) -> dict:
    result = runner.invoke(app, ["model", "summary", "--json", *args])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def _count(module, *, without=None) -> tuple[int, int]:
    skip = {id(p) for p in without.parameters()} if without is not None else set()
    params = [p for p in module.parameters() if id(p) not in skip]
    return sum(p.numel() for p in params if p.requires_grad), sum(p.numel() for p in params)


def test_summary_json_counts_match_the_built_model() -> None:
    from models.i2ploc import build_model
    from orchestrator.config import resolve_config

    out = _summary("--preset", "tiny", "--set", "model.image_trainable_blocks=1")
    model = build_model(resolve_config(preset="tiny", overrides={"model.image_trainable_blocks": 1}).model)
    for key, module, without in (
        ("image_encoder", model.image_tower, model.image_tower.head),  # the tower less its aggregation head
        ("image_aggregator", model.image_tower.head, None),
        ("point_encoder", model.point_tower, model.point_tower.head),
        ("point_aggregator", model.point_tower.head, None),
    ):
        assert (out["modules"][key]["trainable"], out["modules"][key]["total"]) == _count(module, without=without), key
    assert out["modules"]["image_encoder"]["trainable"] < out["modules"]["image_encoder"]["total"]
    assert out["total"]["trainable"] == sum(_count(model)[:1])
    assert out["preset"] == "tiny" and out["tokens"] == {"image": 128, "point": 64} and out["descriptor_dim"] == 64


def test_set_options_reach_the_model() -> None:
    base = _summary("--preset", "tiny")
    plain = _summary("--preset", "tiny", "--set", "model.aggregator=netvlad", "--set", "model.point_tokens=32")
    assert plain["modules"]["image_aggregator"]["total"] != base["modules"]["image_aggregator"]["total"]
    assert plain["tokens"]["point"] == 32


def test_summary_table_names_every_module() -> None:
    result = runner.invoke(app, ["model", "summary", "--preset", "small"])
    assert result.exit_code == 0, result.output
    for label in ("image ViT", "image NetVLAD", "point encoder", "point NetVLAD", "total"):
        assert label in result.stdout


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--set", "model.clusterz=3"], "model.clusterz"),
        (["--set", "model.clusters=0"], "model.clusters"),
        (["--set", "model.pretrained=missing-weights.pt"], "missing-weights.pt: file not found"),
        (["--set", "model.pretrained=random.pt"], "missing keys: cls_token, pos_embed"),
        (["--set", "model.pretrained=random.pt"], "unexpected keys: foo.weight"),
    ],
)
def test_user_errors_exit_2_with_one_line(
    args: list[str], needle: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, tmp_path: Path
) -> None:
    monkeypatch.chdir(tmp_path)
    torch.save({"foo.weight": torch.zeros(3)}, tmp_path / "random.pt")  # a checkpoint of something else
    # Through the runner the error surfaces as a UserError ...
    result = runner.invoke(app, ["model", "summary", *args])
    assert isinstance(result.exception, UserError) and needle in str(result.exception)
    # ... and the real entry point prints it on one line with exit code 2.
    monkeypatch.setattr(sys, "argv", ["i2ploc", "model", "summary", *args])
    with pytest.raises(SystemExit) as exit_info:
        main()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and err.startswith("error:")
