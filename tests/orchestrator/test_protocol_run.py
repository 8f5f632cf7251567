"""The paper's protocol in a tracked run: per-sequence test metrics, the F1 definition, untrained paper preset."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import train_world
from protocol_world import write_dataset

from models.config import MODEL_PRESETS
from orchestrator import tags as T
from orchestrator import tracking
from orchestrator.config import resolve_config
from orchestrator.runner import execute_run, protocol_tags


@pytest.fixture(autouse=True)
def store(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> str:
    uri = train_world.shared_store_uri(tmp_path_factory)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    return uri


def _paper_at_tiny_size(data: Path, **over):
    """The paper preset (its name, recipe and checks) with the tiny model's sizes, for seconds per run."""
    model = {f"model.{k}": list(v) if isinstance(v, tuple) else v for k, v in MODEL_PRESETS["tiny"].items()}
    base = {**model, "data.path": str(data), "data.num_points": 256, "data.workers": 0, "data.cache": False,
            "model.point_tokens": 16, "model.group_size": 8, "train.epochs": 1, "train.batch_size": 4,
            "train.grad_accum": 1, "train.warmup_epochs": 0, "eval.diagnostics": False, "eval.batch_size": 8}
    return resolve_config(preset="paper", overrides={**base, **over})


@pytest.mark.slow  # one tracked training run (~10 s on a quiet 2-core machine); the parts are tested fast
def test_per_sequence_metrics_f1_definition_and_untrained_paper_preset_are_tracked(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    splits = {"a": "train", "b": "train", "v": "val", "urban": "test", "highway": "test"}
    data = write_dataset(tmp_path / "ds", stored=(64, 128), frames=16, splits=splits)
    cfg = _paper_at_tiny_size(data)
    with caplog.at_level(logging.WARNING, logger="orchestrator.runner"):
        out = execute_run(cfg, run_dir=tmp_path / "run", experiment="test-protocol", run_name="paper-untrained")
    assert out.status == "FINISHED", out.error
    assert any("model.pretrained" in r.getMessage() for r in caplog.records)
    info = tracking.get_run(out.run_id)
    assert info.tags[T.PRETRAINED] == "none"
    assert info.tags[T.MAX_F1_DEFINITION] == "paper" and info.params["eval.f1"] == "paper"
    m = info.metrics
    for seq in ("urban", "highway"):
        for key in ("recall@1", "recall@20", "max_f1", "queries", "3d2d/recall@1"):
            assert f"test/{seq}/{key}" in m, sorted(m)
    # 16 frames 0.8 m apart: queries at frames 4, 8 and 12 of each sequence; the pooled numbers are over both
    assert m["test/urban/queries"] == m["test/highway/queries"] == 3 and m["test/queries"] == 6
    pooled = (m["test/urban/recall@1"] + m["test/highway/recall@1"]) / 2
    assert m["test/recall@1"] == pytest.approx(pooled)


def test_protocol_tags_only_mark_the_paper_preset_without_weights(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="orchestrator.runner"):
        tiny = protocol_tags(resolve_config(preset="tiny", overrides={"eval.f1": "place_recognition"}))
    assert tiny == {T.MAX_F1_DEFINITION: "place_recognition"} and not caplog.records
    weights = protocol_tags(resolve_config(preset="paper", overrides={"model.pretrained": "vit_s16.pth"}))
    assert T.PRETRAINED not in weights
    assert protocol_tags(resolve_config(preset="paper"))[T.PRETRAINED] == "none"
