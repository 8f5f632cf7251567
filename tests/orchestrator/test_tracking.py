"""The MLflow layer against a real SQLite store in tmp_path."""

from __future__ import annotations

from pathlib import Path

import pytest
from train_world import shared_store_uri

from orchestrator import tracking
from orchestrator.config import config_hash, config_to_yaml, flatten_config, resolve_config


@pytest.fixture
def store_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return Path(shared_store_uri(tmp_path_factory)[len("sqlite:///"):]).parent


@pytest.fixture
def store(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> str:
    uri = shared_store_uri(tmp_path_factory)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    return uri


def test_tracking_uri_honours_the_environment(store: str, monkeypatch: pytest.MonkeyPatch):
    assert tracking.tracking_uri() == store
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    assert tracking.tracking_uri() == "sqlite:///mlruns/mlflow.db"


def test_params_tags_metrics_artifacts_and_status_land(store: str, store_dir: Path, tmp_path: Path):
    cfg = resolve_config(preset="tiny")
    tr = tracking.start_run(experiment="track-a", run_name="r1", tags={"row": "baseline"})
    tracking.log_provenance(tr, params=flatten_config(cfg), config_yaml=config_to_yaml(cfg),
                            config_hash=config_hash(cfg), device="cpu")
    for step in range(1, 51):
        tr.log_metrics({"train/loss": 1.0 / step, "train/lr_image": 1e-3}, step=step)
    assert tr.batches_written == 0  # buffered, nothing written per call
    tr.log_metrics({"val/recall@1": 0.25}, step=0)
    tr.flush()
    assert tr.batches_written == 1  # 101 values in one log_batch
    f = tmp_path / "note.txt"
    f.write_text("hello")
    tr.log_artifact(f, artifact_path="extra")
    tr.terminate(status="FINISHED")

    info = tracking.get_run(tr.run_id)
    assert info is not None and info.status == "FINISHED"
    assert info.params["model.saliency"] == "True" and len(info.params) == len(flatten_config(cfg))
    assert info.tags["row"] == "baseline" and info.tags["i2ploc.config_hash"] == config_hash(cfg)
    assert info.tags["git.dirty"] in ("true", "false") and info.tags["version.torch"]
    hist = tracking.metric_history(tr.run_id, "train/loss")
    assert [s for s, _ in hist] == list(range(1, 51)) and hist[-1][1] == pytest.approx(0.02)
    # "@" is not allowed in MLflow names: stored encoded, read back as our key.
    assert info.metrics["val/recall@1"] == 0.25 and tracking.metric_history(tr.run_id, "val/recall@1") == [(0, 0.25)]
    assert tracking.mlflow_key("val/recall@1") == "val/recall_at_1"
    arts = tracking.list_artifacts(tr.run_id)
    assert "config.yaml" in arts and "extra" in arts
    # Artifacts live beside the SQLite store, under artifacts/<experiment>.
    assert info.artifact_uri.startswith((store_dir / "artifacts" / "track-a").as_uri())
    got = tracking.download_artifact(tr.run_id, "config.yaml", dst=tmp_path / "dl")
    assert resolve_config(preset="tiny") == cfg and got.read_text() == config_to_yaml(cfg)


def test_parent_child_failed_with_error_tag_and_reopen(store: str):
    parent = tracking.start_run(experiment="track-study", run_name="launch")
    child = tracking.start_run(experiment="track-study", run_name="row-0", parent_run_id=parent.run_id)
    child.terminate(status="FAILED", error="non-finite loss at epoch 1")
    info = tracking.get_run(child.run_id)
    assert info.tags[tracking.PARENT_TAG] == parent.run_id
    assert info.status == "FAILED" and "non-finite" in info.tags[tracking.ERROR_TAG]
    again = tracking.reopen_run(run_id=child.run_id)
    info = tracking.get_run(again.run_id)
    assert info.status == "RUNNING" and tracking.ERROR_TAG not in info.tags
    again.terminate(status="KILLED")
    assert tracking.get_run(child.run_id).status == "KILLED"
    with pytest.raises(ValueError, match="status"):
        again.terminate(status="DONE")
    assert tracking.get_run("0" * 32) is None


def test_large_buffers_are_split_into_batches_of_at_most_1000(store: str):
    tr = tracking.start_run(experiment="track-b", run_name="big")
    for step in range(600):
        tr.log_metrics({"a": step, "b": -step}, step=step)  # 1200 values: one automatic flush at 1000
    assert tr.batches_written == 1
    tr.terminate(status="FINISHED")
    assert tr.batches_written == 2
    assert len(tracking.metric_history(tr.run_id, "b")) == 600
