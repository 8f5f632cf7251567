"""Each baseline family trains, evaluates and tracks through the same runner (tiny synthetic world, real SQLite store)."""

from __future__ import annotations

from pathlib import Path

import pytest
import train_world
from cli_helpers import assert_one_error_line, make_prepared, run_i2ploc

from orchestrator import tracking
from orchestrator.config import resolve_config
from orchestrator.runner import execute_run
from orchestrator.study import load_study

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


def test_paper_baselines_study_has_every_family_with_its_loss_and_table_2() -> None:
    study = load_study(Path(__file__).resolve().parents[2] / "studies" / "paper-baselines.yaml")
    first = {row: study.runs_of(row)[0].config for row in study.rows}
    kinds = {row: (c.model.family, c.loss.kind) for row, c in first.items()}
    assert kinds == {
        "AE-Spherical": ("ae_spherical", "triplet"),
        "SCNN-Contrast": ("ae_spherical", "infonce"),
        "LIP-Loc": ("lip_loc", "clip_soft"),
        "SaliencyI2PLoc-quarter": ("saliencyi2ploc", "infonce"),
        "SaliencyI2PLoc": ("saliencyi2ploc", "infonce"),
    }
    assert first["SaliencyI2PLoc-quarter"].data.train_frames == "quarter"
    assert first["SaliencyI2PLoc"].data.train_frames == "all"
    assert first["LIP-Loc"].loss.temperature == 1.0
    assert first["AE-Spherical"].loss.triplet_negatives == 5  # as published
    ref = study.spec.reference.values
    assert set(ref) == set(study.rows)
    assert ref["AE-Spherical"] == {"recall@1": 41.57, "recall@5": 60.54, "recall@20": 79.52, "max_f1": 0.59}
    assert ref["SaliencyI2PLoc"]["recall@1"] == 78.92
    # fixed epochs, no wall-clock budget (the table must not depend on the machine's load)
    assert {c.train.max_minutes for c in first.values()} == {None}
    assert first["AE-Spherical"].loss.triplet_anchors == 384 and first["SCNN-Contrast"].loss.triplet_anchors is None


def test_triplet_loss_on_a_split_without_tuples_is_one_error_line_and_writes_nothing(tmp_path: Path) -> None:
    # make_prepared's frames all lie within a few metres: no negative beyond 40 m for any of them
    data = make_prepared(tmp_path / "data", frames=6)
    res = run_i2ploc("train", "-d", str(data), "--set", "loss.kind=triplet", "--set", "model.family=ae_spherical",
                     "--set", "train.batch_size=2", "--run-dir", str(tmp_path / "run"), cwd=tmp_path)
    assert_one_error_line(res, code=2, needle="loss.kind=triplet: 0 of 6 train frames")
    assert not (tmp_path / "run").exists() and not (tmp_path / "mlruns").exists()


@pytest.mark.slow
@pytest.mark.parametrize(("family", "epochs"), [("cattaneo", 2), ("vxp", 3)])
def test_staged_recipe_trains_each_stage_through_the_runner(family: str, epochs: int,
                                                            tmp_path_factory: pytest.TempPathFactory,
                                                            tmp_path: Path) -> None:
    import torch

    world = train_world.memo_world(tmp_path_factory)
    over = {"data.path": str(world), "data.num_points": 512, "model.family": family, "model.group_size": 1,
            "model.point_tokens": 512, "train.recipe": family, "train.batch_size": 4, "train.epochs": epochs,
            "data.color_jitter": 0.0, "data.augment_yaw": False, "eval.diagnostics": False}
    cfg = resolve_config(preset="tiny", overrides=over)
    assert cfg.train.optimizer == "adam" and cfg.train.warmup_epochs == 0
    out = execute_run(cfg, run_dir=tmp_path / "run", experiment="test-baselines", run_name=f"staged-{family}")
    assert out.status == "FINISHED", out.error
    stages = [int(v) for _, v in tracking.metric_history(out.run_id, "train/stage")]
    assert sorted(set(stages)) == list(range(epochs)) and stages == sorted(stages)  # one stage per epoch, in order
    lrs = [v for _, v in tracking.metric_history(out.run_id, "train/lr_image")]
    assert lrs[0] == pytest.approx(1e-5)  # the teacher's Adam rate, not the preset's
    last = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert last["stages"]["stage_name"] == ("student" if family == "cattaneo" else "global")
    assert {"test/recall@1", "val/recall@1"} <= set(out.metrics)


def test_paper_kitti_study_has_tab_3s_rows_with_their_recipes_and_references() -> None:
    study = load_study(Path(__file__).resolve().parents[2] / "studies" / "paper-kitti.yaml")
    first = {row: study.runs_of(row)[0].config for row in study.rows}
    assert {row: (c.model.family, c.train.recipe) for row, c in first.items()} == {
        "AE-Spherical": ("ae_spherical", "ae_spherical"), "Cattaneo": ("cattaneo", "cattaneo"),
        "VXP": ("vxp", "vxp"), "SaliencyI2PLoc": ("saliencyi2ploc", None)}
    assert {c.train.epochs for c in first.values()} == {4}  # the same budget for every row
    ref = study.spec.reference.values
    assert ref["VXP"] == {"recall@1": 41.01, "recall@5": 45.02, "recall@20": 63.00, "max_f1": 0.40}
    assert ref["Cattaneo"]["recall@20"] == 44.79 and ref["SaliencyI2PLoc"]["max_f1"] == 0.49
    assert ref["AE-Spherical"]["recall@1"] == 24.18
