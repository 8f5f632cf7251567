"""A stop signal mid-epoch: checkpoint after the current optimiser step, resume in the same MLflow run
(from the run folder, or from the artifact store on a host without it), bit-identical to a run that
was never stopped; torn and unwritable checkpoints."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch
import train_world
from train_world import tiny_world

from orchestrator import stop
from orchestrator import tags as T
from orchestrator import tracking
from orchestrator.checkpoint_sync import LAST_ARTIFACT
from orchestrator.config import config_hash, resolve_config
from orchestrator.runner import execute_run
from orchestrator.train.checkpoint import CheckpointWriteError, load_resumable, save_resumable
from orchestrator.train.encode import make_loader, shuffled_order


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_world(tmp_path_factory)


@pytest.fixture(autouse=True)
def store(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> str:
    uri = train_world.shared_store_uri(tmp_path_factory)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    stop.reset()
    yield uri
    stop.reset()


def _cfg(data: Path, **over):
    base = {"data.path": str(data), "train.batch_size": 4, "data.num_points": 1024, "train.log_every": 1,
            "train.epochs": 2, "eval.diagnostics": False, "data.workers": 0}
    return resolve_config(preset="tiny", overrides={**base, **over})


def _stop_at(epoch: int, batch: int):
    def on_step(e: int, b: int, n: int) -> None:
        assert b <= n
        if (e, b) == (epoch, batch):
            stop.request("stopped by SIGTERM (test)")
    return on_step


@pytest.fixture(scope="module")
def uninterrupted(world: Path, tmp_path_factory: pytest.TempPathFactory):
    cfg = _cfg(world)
    out = execute_run(cfg, run_dir=tmp_path_factory.mktemp("full"), experiment="test-preempt", run_name="full")
    assert out.status == "FINISHED", out.error
    return out


def test_the_resumed_loader_order_is_the_loaders_own() -> None:
    """Skipping the first batches of an epoch reads exactly the batches the unskipped loader would."""
    items = list(range(37))
    for seed in (0, 7, 100_003):
        full = [b.tolist() for b in make_loader(items, batch_size=4, shuffle=True, seed=seed, workers=0, drop_last=True)]
        assert [x for b in full for x in b] == shuffled_order(37, seed=seed)[:36]
        rest = [b.tolist() for b in make_loader(items, batch_size=4, shuffle=True, seed=seed, workers=0,
                                                drop_last=True, skip=12)]
        assert rest == full[3:]


def test_a_stop_mid_epoch_resumes_the_same_run_bit_identically(world: Path, tmp_path: Path, uninterrupted) -> None:
    cfg = _cfg(world)
    run_dir = tmp_path / "cut"
    with pytest.raises(stop.Preempted, match="epoch 1, batch 2"):
        execute_run(cfg, run_dir=run_dir, experiment="test-preempt", run_name="cut", step_callback=_stop_at(1, 2))
    ckpt = load_resumable(run_dir)
    assert ckpt["epoch"] == 0 and ckpt["partial"]["epoch"] == 1 and ckpt["partial"]["batches"] == 2
    run_id = ckpt["mlflow_run_id"]
    info = tracking.get_run(run_id)
    assert info.status == "KILLED" and info.tags[T.PREEMPTED] == "1"  # resumable: neither FINISHED nor FAILED
    assert "SIGTERM" in info.tags[T.PREEMPT_REASON]
    stop.reset()
    resumed = execute_run(cfg, run_dir=run_dir, experiment="test-preempt", run_name="cut")
    assert resumed.status == "FINISHED" and resumed.run_id == run_id
    assert resumed.metrics == uninterrupted.metrics  # bit for bit (data.workers 0, CPU)
    assert [s for s, _ in tracking.metric_history(run_id, "val/recall@1")] == [0, 1, 2]  # no epoch repeated


def test_a_run_moved_to_a_host_without_its_folder_resumes_from_the_artifact_store(
        world: Path, tmp_path: Path, uninterrupted) -> None:
    cfg = _cfg(world)
    tags = {T.CONFIG_HASH: config_hash(cfg), T.ROW: "r", T.SEED: "0"}
    here, there = tmp_path / "host-a", tmp_path / "host-b"
    with pytest.raises(stop.Preempted):
        execute_run(cfg, run_dir=here, experiment="test-preempt-moved", run_name="moved", tags=tags,
                    step_callback=_stop_at(2, 3))
    run_id = load_resumable(here)["mlflow_run_id"]
    info = tracking.get_run(run_id)
    assert info.tags[T.LAST_CHECKPOINT].startswith("sha256=") and "epoch=1" in info.tags[T.LAST_CHECKPOINT]
    assert sorted(tracking.list_artifacts(run_id, "checkpoints")) == ["checkpoints/best.pt", LAST_ARTIFACT]  # one of each
    shutil.rmtree(here)  # the other host has nothing of it
    stop.reset()
    resumed = execute_run(cfg, run_dir=there, experiment="test-preempt-moved", run_name="moved", tags=tags)
    assert resumed.status == "FINISHED" and resumed.run_id == run_id
    assert resumed.metrics == uninterrupted.metrics
    assert [s for s, _ in tracking.metric_history(run_id, "val/recall@1")] == [0, 1, 2]


def test_a_tampered_upload_is_not_used(world: Path, tmp_path: Path) -> None:
    """The downloaded file must match the recorded size and hash: otherwise a fresh start (logged)."""
    cfg = _cfg(world, **{"train.epochs": 1})
    tags = {T.CONFIG_HASH: config_hash(cfg)}
    here = tmp_path / "a"
    with pytest.raises(stop.Preempted):
        execute_run(cfg, run_dir=here, experiment="test-preempt-tamper", run_name="t", tags=tags,
                    step_callback=_stop_at(1, 1))
    run_id = load_resumable(here)["mlflow_run_id"]
    tracking.Tracker(run_id=run_id).set_tags({T.LAST_CHECKPOINT: "sha256=" + "0" * 64 + " size=1 epoch=0"})
    stop.reset()
    fresh = execute_run(cfg, run_dir=tmp_path / "b", experiment="test-preempt-tamper", run_name="t", tags=tags)
    assert fresh.status == "FINISHED" and fresh.run_id != run_id  # not resumed from the unverified file


def test_a_torn_last_checkpoint_falls_back_to_the_previous_one(world: Path, tmp_path: Path, uninterrupted) -> None:
    cfg = _cfg(world)
    run_dir = tmp_path / "torn"
    with pytest.raises(stop.Preempted):
        execute_run(cfg, run_dir=run_dir, experiment="test-preempt", run_name="torn", step_callback=_stop_at(2, 2))
    last = run_dir / "last.pt"
    assert (run_dir / "last.prev.pt").is_file()
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 3])  # a crash mid-write
    stop.reset()
    resumed = execute_run(cfg, run_dir=run_dir, experiment="test-preempt", run_name="torn")
    assert resumed.status == "FINISHED" and resumed.metrics == uninterrupted.metrics
    assert tracking.get_run(resumed.run_id).status == "FINISHED"


def test_nothing_readable_starts_afresh_instead_of_failing_every_retry(world: Path, tmp_path: Path) -> None:
    cfg = _cfg(world, **{"train.epochs": 1})
    run_dir = tmp_path / "garbage"
    run_dir.mkdir()
    (run_dir / "last.pt").write_bytes(b"PK\x03\x04 not a zip")
    out = execute_run(cfg, run_dir=run_dir, experiment="test-preempt", run_name="garbage")
    assert out.status == "FINISHED", out.error


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root")
def test_a_disk_that_fills_during_a_checkpoint_keeps_the_previous_one(tmp_path: Path) -> None:
    mnt = tmp_path / "small"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], check=True)
    try:
        small = {"w": torch.zeros(1000)}
        save_resumable({"format": "i2ploc-checkpoint/1", "epoch": 1, **small}, mnt)
        with pytest.raises(CheckpointWriteError, match="could not write checkpoint"):
            save_resumable({"format": "i2ploc-checkpoint/1", "epoch": 2, "w": torch.zeros(2_000_000)}, mnt)
        assert load_resumable(mnt)["epoch"] == 1  # the good one is still there
        assert not [p for p in mnt.iterdir() if p.name.endswith(".tmp")]  # no half-written file left
        save_resumable({"format": "i2ploc-checkpoint/1", "epoch": 3, **small}, mnt)  # space again: fine
        assert load_resumable(mnt)["epoch"] == 3
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
