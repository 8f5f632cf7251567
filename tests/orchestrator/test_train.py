"""The training loop end to end on a very small synthetic dataset, tracked in a real SQLite store."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import train_world
from matplotlib.image import imread
from train_world import tiny_world

from orchestrator import tracking
from orchestrator.config import resolve_config
from orchestrator.errors import StopRun
from orchestrator.runner import DIAGNOSTICS_ERROR_TAG, execute_run
from orchestrator.train import lr_at, rng_state, set_rng_state


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_world(tmp_path_factory)


@pytest.fixture(scope="module")
def memo_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return train_world.memo_world(tmp_path_factory)


@pytest.fixture(autouse=True)
def store(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> str:
    uri = train_world.shared_store_uri(tmp_path_factory)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    return uri


def _cfg(data: Path, **over):
    base = {"data.path": str(data), "train.batch_size": 8, "data.num_points": 1024, "train.log_every": 1}
    return resolve_config(preset="tiny", overrides={**base, **over})


def test_loss_falls_val_recall_rises_and_everything_is_tracked(memo_world: Path, tmp_path: Path):
    # A 5 m radius makes the untrained recall low (a handful of positives out of ~26); batches of 4
    # without warm-up, colour jitter and yaw augmentation give enough optimiser steps to memorise in 4 short epochs.
    cfg = _cfg(memo_world, **{"train.epochs": 4, "eval.positive_radius": 5.0, "train.batch_size": 4,
                              "train.warmup_epochs": 0, "data.color_jitter": 0.0,
                              "data.augment_yaw": False})
    seen: list[tuple[int, float]] = []
    out = execute_run(cfg, run_dir=tmp_path / "run", experiment="test-train", run_name="learn",
                      epoch_callback=lambda e, m: seen.append((e, m["val/recall@1"])))
    assert out.status == "FINISHED", out.error
    assert [e for e, _ in seen] == [0, 1, 2, 3, 4]
    r1 = tracking.metric_history(out.run_id, "val/recall@1")
    assert [s for s, _ in r1] == [0, 1, 2, 3, 4]
    assert max(v for _, v in r1[1:]) > r1[0][1]  # above the untrained model's value
    loss = tracking.metric_history(out.run_id, "train/epoch_loss")
    assert loss[-1][1] < loss[0][1]
    info = tracking.get_run(out.run_id)
    assert info.status == "FINISHED" and info.params["train.epochs"] == "4"
    assert {"test/recall@1", "test/max_f1", "val/recall@1", "best_epoch"} <= set(out.metrics)
    assert info.metrics["best/val/recall@1"] == out.metrics["val/recall@1"]
    assert info.metrics["test/recall@1"] == out.metrics["test/recall@1"]
    assert {"train/loss", "train/infonce", "train/lr_image", "train/samples_per_s"} <= set(info.metrics)
    arts = set(tracking.list_artifacts(out.run_id))
    assert {"config.yaml", "checkpoints", "test_queries_2d3d.csv", "plots"} <= arts
    _assert_diagnostic_plots(out.run_id, tmp_path / "artifacts")
    assert DIAGNOSTICS_ERROR_TAG not in info.tags
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    assert out.metrics["val/recall@1"] == pytest.approx(max(v for _, v in r1))
    assert best["epoch"] == out.metrics["best_epoch"]


# Every per-run diagnostic of the test split (the tiny preset has saliency on; 3 retrieval examples).
DIAGNOSTIC_PLOTS = {"pr_curve", "recall_curve", "similarity_matrix", "image_saliency", "point_saliency",
                    "image_clusters", "point_clusters", "retrieval_0", "retrieval_1", "retrieval_2", "embedding_tsne"}


def _assert_diagnostic_plots(run_id: str, dst: Path) -> None:
    names = tracking.list_artifacts(run_id, "plots")
    stems = [Path(n).stem for n in names]
    assert all(n.endswith(".png") for n in names), names
    assert DIAGNOSTIC_PLOTS <= set(stems), sorted(stems)
    # one PR and one Recall@N plot: drawn in one place only
    assert sum("pr_curve" in s for s in stems) == 1 and sum("recall" in s for s in stems) == 1, sorted(stems)
    folder = tracking.download_artifact(run_id, "plots", dst=dst)
    for stem in DIAGNOSTIC_PLOTS:
        pixels = imread(folder / f"{stem}.png")  # decodes: a real PNG
        assert pixels.shape[0] > 100 and pixels.shape[1] > 100, stem
        assert pixels[..., :3].std() > 0.02, f"{stem}.png looks blank"


def test_nan_loss_fails_the_run_with_step_and_terms(world: Path, tmp_path: Path):
    # tau below float32's smallest normal number: sim / tau overflows and the InfoNCE is NaN.
    cfg = _cfg(world, **{"train.epochs": 1, "loss.temperature": 1e-39})
    out = execute_run(cfg, run_dir=tmp_path / "run", experiment="test-train", run_name="nan")
    assert out.status == "FAILED"
    assert "non-finite loss at epoch 1, optimiser step 0" in out.error and "infonce=" in out.error
    info = tracking.get_run(out.run_id)
    assert info.status == "FAILED" and "non-finite loss" in info.tags[tracking.ERROR_TAG]


def test_stop_run_from_the_callback_sets_status_and_reason(world: Path, tmp_path: Path):
    def prune(epoch, metrics):
        raise StopRun(status="KILLED", reason="pruned at epoch 0")

    out = execute_run(_cfg(world, **{"train.epochs": 3}), run_dir=tmp_path / "run", experiment="test-train",
                      run_name="pruned", epoch_callback=prune)
    info = tracking.get_run(out.run_id)
    assert out.status == "KILLED" and info.status == "KILLED"
    assert info.tags[tracking.STOP_REASON_TAG] == "pruned at epoch 0"


def test_resume_after_ctrl_c_reproduces_the_uninterrupted_run(world: Path, tmp_path: Path):
    # eval.diagnostics off: only the plots drawn from the descriptors (and a faster test)
    cfg = _cfg(world, **{"train.epochs": 2, "eval.diagnostics": False})
    full = execute_run(cfg, run_dir=tmp_path / "full", experiment="test-train", run_name="full")
    assert full.status == "FINISHED", full.error
    assert sorted(tracking.list_artifacts(full.run_id, "plots")) == [
        "plots/pr_curve.png", "plots/recall_curve.png", "plots/similarity_matrix.png"]

    def interrupt(epoch, metrics):
        if epoch == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        execute_run(cfg, run_dir=tmp_path / "cut", experiment="test-train", run_name="cut", epoch_callback=interrupt)
    first_id = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)["mlflow_run_id"]
    assert tracking.get_run(first_id).status == "KILLED"
    resumed = execute_run(cfg, run_dir=tmp_path / "cut", experiment="test-train", run_name="cut")
    assert resumed.status == "FINISHED" and resumed.run_id == first_id  # the same MLflow run
    assert set(resumed.metrics) == set(full.metrics)
    for key, value in full.metrics.items():
        assert resumed.metrics[key] == pytest.approx(value, abs=1e-6, nan_ok=True), key
    assert [s for s, _ in tracking.metric_history(first_id, "val/recall@1")] == [0, 1, 2]


def test_rng_state_round_trips_through_weights_only_load(tmp_path: Path):
    state = rng_state()
    torch.save(state, tmp_path / "rng.pt")
    a = torch.rand(3)
    set_rng_state(torch.load(tmp_path / "rng.pt", weights_only=True))
    assert torch.equal(torch.rand(3), a)


def test_learning_rate_warms_up_then_follows_the_cosine():
    kw = dict(base_lr=1e-3, warmup_steps=10, total_steps=110, warmup_start_lr=1e-4, min_lr=1e-5)
    assert lr_at(step=0, **kw) == pytest.approx(1e-4)
    assert lr_at(step=5, **kw) == pytest.approx(5.5e-4)
    assert lr_at(step=10, **kw) == pytest.approx(1e-3)
    assert lr_at(step=60, **kw) == pytest.approx(1e-5 + 0.5 * (1e-3 - 1e-5))
    assert lr_at(step=110, **kw) == pytest.approx(1e-5)


@pytest.fixture
def restore_threads():
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    with threadpool_limits(limits=None):  # leaves every BLAS/OpenMP pool as it was on exit
        yield
    torch.set_num_threads(before)


def test_train_threads_pins_the_count_and_every_run_records_its_numerics(world: Path, tmp_path: Path,
                                                                          restore_threads) -> None:
    from orchestrator import tags
    from orchestrator.config import config_hash

    cfg = _cfg(world, **{"train.epochs": 1, "train.threads": 1, "eval.diagnostics": False})
    out = execute_run(cfg, run_dir=tmp_path / "run", experiment="test-train", run_name="threads")
    assert out.status == "FINISHED", out.error
    info = tracking.get_run(out.run_id)
    assert info.tags[tags.TORCH_THREADS] == "1" and torch.get_num_threads() == 1
    assert info.tags[tags.PRECISION] in ("fp32", "bf16") and info.tags[tags.DEVICE].startswith("cpu")
    assert "OMP_NUM_THREADS=" in info.tags[tags.THREAD_ENV] and info.tags[tags.TORCH_INTEROP_THREADS].isdigit()
    # Every loaded BLAS / OpenMP pool is pinned too (numpy's BLAS, torch's OpenMP).
    pools = info.tags[tags.BLAS_THREADS].split(";")
    assert pools and all(p.endswith("=1") for p in pools), pools
    # Set, the key is part of the config's identity; unset, hashes are those from before the key.
    unset = _cfg(world, **{"train.epochs": 1, "eval.diagnostics": False})
    assert config_hash(cfg) != config_hash(unset)
    assert config_hash(unset) == config_hash(_cfg(world, **{"train.epochs": 1, "eval.diagnostics": False}))


def test_skip_bad_samples_trains_on_and_counts_them(world: Path, tmp_path: Path):
    import shutil

    import yaml

    data = tmp_path / "data"
    shutil.copytree(world, data)
    meta = yaml.safe_load((data / "dataset.yaml").read_text())
    train_seq = next(n for n, s in meta["sequences"].items() if s["split"] == "train")
    png = sorted((data / train_seq).rglob("*.png"))[5]
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"not a png" * 10)  # undecodable, found only mid-epoch
    frames = meta["sequences"][train_seq]["frames"]
    cfg = _cfg(data, **{"train.epochs": 1, "train.batch_size": 2, "data.on_bad_sample": "skip",
                        "eval.diagnostics": False})
    assert frames % 2 == 0  # no partial batch is dropped: the bad pair is met exactly once per epoch
    out = execute_run(cfg, run_dir=tmp_path / "run", experiment="test-train", run_name="skip")
    assert out.status == "FINISHED", out.error
    assert tracking.metric_history(out.run_id, "train/skipped_samples")[-1][1] == 1.0
    failing = execute_run(_cfg(data, **{"train.epochs": 1, "train.batch_size": 2, "eval.diagnostics": False}),
                          run_dir=tmp_path / "run-fail", experiment="test-train", run_name="fail")
    assert failing.status == "FAILED" and png.name in (failing.error or "")
