"""Each baseline family trains, evaluates and tracks through the same runner (tiny synthetic world, real SQLite store)."""

from __future__ import annotations

from pathlib import Path

import pytest
import train_world

from orchestrator import tracking
from orchestrator.config import resolve_config
from orchestrator.runner import execute_run

# The tiny world's sequences are ~80 m long: radii scaled down so that every frame has tuples.
FAMILIES = {
    "ae-spherical": {"model.family": "ae_spherical", "loss.kind": "triplet", "train.batch_size": 2,
                     "loss.triplet_positive_radius": 5.0, "loss.triplet_negative_radius": 15.0,
                     "loss.triplet_negatives": 2},
    "scnn-contrast": {"model.family": "ae_spherical"},
    "lip-loc": {"model.family": "lip_loc", "loss.kind": "clip_soft", "loss.temperature": 1.0,
                "model.image_size": [64, 64], "data.resize": "stretch"},  # square as LIP-Loc's 224 x 224
}


@pytest.fixture(autouse=True)
def store(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> str:
    uri = train_world.shared_store_uri(tmp_path_factory)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    return uri


@pytest.mark.slow
@pytest.mark.parametrize("family", list(FAMILIES))
def test_family_trains_and_its_loss_falls(family: str, tmp_path_factory: pytest.TempPathFactory,
                                          tmp_path: Path) -> None:
    world = train_world.memo_world(tmp_path_factory)
    over = {"data.path": str(world), "data.num_points": 1024, "model.group_size": 1, "model.point_tokens": 1024,
            "train.batch_size": 4, "train.epochs": 3, "train.warmup_epochs": 0, "data.color_jitter": 0.0,
            "data.augment_yaw": False, "eval.diagnostics": False, **FAMILIES[family]}
    cfg = resolve_config(preset="tiny", overrides=over)
    out = execute_run(cfg, run_dir=tmp_path / "run", experiment="test-baselines", run_name=family)
    assert out.status == "FINISHED", out.error
    loss = tracking.metric_history(out.run_id, "train/epoch_loss")
    assert len(loss) == 3 and loss[-1][1] < loss[0][1]
    assert {"test/recall@1", "val/recall@1"} <= set(out.metrics)
    assert tracking.get_run(out.run_id).params["model.family"] == cfg.model.family
