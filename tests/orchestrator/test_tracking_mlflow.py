"""What MLflow's UI reads from our runs (issue 12): experiment kind and note, user / source / commit,
dataset lineage, system metrics, `best/*` at the best epoch, and the refusal to write into another
folder's artifacts after a project folder was copied. Real SQLite stores throughout."""

from __future__ import annotations

import getpass
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import train_world
import yaml

from orchestrator import tracking
from orchestrator.config import resolve_config
from orchestrator.data.lineage import dataset_digest, describe
from orchestrator.errors import UserError
from orchestrator.runner import execute_run

REPO = Path(__file__).resolve().parents[2]


def _uri(folder: Path) -> str:
    folder.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{folder / 'mlflow.db'}"


def _tags(uri: str, run_id: str) -> dict[str, str]:
    return dict(tracking.client(uri).get_run(run_id).data.tags)


def test_experiments_open_as_model_training_with_a_note(tmp_path: Path) -> None:
    uri = _uri(tmp_path / "mlruns")
    exp_id = tracking.experiment_id("demo", uri=uri, description="rows x seeds\n\nStudy file: demo.yaml")
    tags = tracking.client(uri).get_experiment(exp_id).tags
    assert tags["mlflow.experimentKind"] == "custom_model_development"
    assert tags["mlflow.note.content"] == "rows x seeds\n\nStudy file: demo.yaml"
    # an experiment created without the tags (an older version, plain MLflow) gets them on next use
    c = tracking.client(uri)
    old = c.create_experiment("old", artifact_location=(tmp_path / "mlruns" / "artifacts" / "old").as_uri())
    assert "mlflow.experimentKind" not in c.get_experiment(old).tags
    assert tracking.experiment_id("old", uri=uri) == old
    assert c.get_experiment(old).tags["mlflow.experimentKind"] == "custom_model_development"


def test_study_description_names_the_study_file(tmp_path: Path) -> None:
    text = tracking.study_description("  Tab. 4 ablations ", path=tmp_path / "demo.yaml")
    assert text.startswith("Tab. 4 ablations\n") and text.endswith(str((tmp_path / "demo.yaml").resolve()))
    assert tracking.study_description("", path=tmp_path / "x.yaml").startswith("i2ploc study")


def test_runs_carry_user_source_commit_and_name(tmp_path: Path) -> None:
    uri = _uri(tmp_path / "mlruns")
    tracker = tracking.start_run(experiment="demo", run_name="baseline-s0", tags={"i2ploc.row": "baseline"}, uri=uri)
    tracker.terminate(status="FINISHED")
    tags = _tags(uri, tracker.run_id)
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert tags["mlflow.user"] == getpass.getuser()
    assert tags["mlflow.source.type"] == "LOCAL"
    assert tags["mlflow.source.name"] == tracking.entry_point()
    assert tags["mlflow.source.git.commit"] == head and len(head) == 40
    assert tags["mlflow.runName"] == "baseline-s0" and tags["i2ploc.row"] == "baseline"


@pytest.mark.parametrize(("argv", "expected"), [
    (["/x/.venv/bin/i2ploc", "study", "run", "demo.yaml", "-w", "2"], "i2ploc study run"),
    (["/x/.venv/bin/i2ploc", "train", "-p", "tiny"], "i2ploc train"),
    (["/x/orchestrator/cli/main.py", "tune", "studies/demo.yaml"], "i2ploc tune"),
    (["/x/.venv/bin/i2ploc", "--system-metrics", "-v", "train", "--set", "x=1"], "i2ploc train"),
    (["/x/.venv/bin/i2ploc"], "i2ploc"),
    ([""], "<console>"),
])
def test_entry_point_is_the_command_not_its_arguments(argv: list[str], expected: str) -> None:
    assert tracking.entry_point(argv) == expected


def test_system_metrics_come_from_mlflows_monitor(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    uri = _uri(tmp_path / "mlruns")
    monkeypatch.setenv("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "1")
    monkeypatch.delenv("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", raising=False)
    assert tracking.system_metrics_enabled(None) is False
    monkeypatch.setenv("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", "true")
    assert tracking.system_metrics_enabled(None) is True
    assert tracking.system_metrics_enabled(False) is False

    plain = tracking.start_run(experiment="demo", run_name="plain", uri=uri, system_metrics=False)
    watched = tracking.start_run(experiment="demo", run_name="watched", uri=uri)  # the env switch
    time.sleep(3.5)
    plain.terminate(status="FINISHED")
    watched.terminate(status="FINISHED")
    metrics = tracking.client(uri).get_run(watched.run_id).data.metrics
    assert {"system/cpu_utilization_percentage", "system/system_memory_usage_megabytes"} <= set(metrics), metrics
    assert 0.0 <= metrics["system/cpu_utilization_percentage"] <= 100.0
    assert len(tracking.client(uri).get_metric_history(watched.run_id, "system/cpu_utilization_percentage")) >= 2
    assert not any(k.startswith("system/") for k in tracking.client(uri).get_run(plain.run_id).data.metrics)


def _fake_prepared(root: Path, *, frames: int = 3) -> Path:
    """The two kinds of files the digest reads: the split file and the per-sequence frame index."""
    meta = {"format": "i2ploc-prepared/1", "source": "synthetic", "image_size": [8, 16],
            "sequences": {"s0": {"split": "train", "frames": frames}, "s1": {"split": "val", "frames": 1},
                          "s2": {"split": "test", "frames": 1}}}
    root.mkdir(parents=True)
    (root / "dataset.yaml").write_text(yaml.safe_dump(meta))
    for name, n in (("s0", frames), ("s1", 1), ("s2", 1)):
        (root / name).mkdir()
        rows = "".join(f"{i},{i}.0,0.0,query,img/{i}.png,sub/{i}.bin\n" for i in range(n))
        (root / name / "index.csv").write_text("frame,east,north,role,image,submap\n" + rows)
    return root


def test_dataset_digest_follows_content_not_location(tmp_path: Path) -> None:
    a = _fake_prepared(tmp_path / "a")
    b = tmp_path / "b"
    shutil.copytree(a, b)
    assert dataset_digest(a) == dataset_digest(b) and len(dataset_digest(a)) == 16
    index = b / "s1" / "index.csv"
    index.write_text(index.read_text().replace("0.0,0.0", "0.5,0.0"))
    assert dataset_digest(b) != dataset_digest(a)
    c = tmp_path / "c"
    shutil.copytree(a, c)
    (c / "dataset.yaml").write_text((c / "dataset.yaml").read_text().replace("split: val", "split: test"))
    assert dataset_digest(c) != dataset_digest(a)  # the split file counts too


def test_dataset_input_names_path_digest_and_context(tmp_path: Path) -> None:
    uri = _uri(tmp_path / "mlruns")
    data = _fake_prepared(tmp_path / "kitti-mini")
    lin = describe(resolve_config(preset="tiny", overrides={"data.path": str(data),
                                                           "data.test_sequences": ["s1", "s2"]}).data)
    assert lin.profile["splits"] == {"train": ["s0"], "val": ["s1"], "test": ["s1", "s2"]}
    tracker = tracking.start_run(experiment="demo", run_name="r", uri=uri)
    tracking.log_dataset(tracker, name=lin.name, path=lin.path, digest=lin.digest, context="train", profile=lin.profile)
    tracker.terminate(status="FINISHED")
    [ds] = tracking.run_datasets(tracker.run_id, uri=uri)
    assert ds["name"] == "kitti-mini" and ds["digest"] == dataset_digest(data) and ds["context"] == "train"
    assert yaml.safe_load(ds["source"])["uri"] == data.resolve().as_uri()
    assert yaml.safe_load(ds["profile"])["frames"] == {"s0": 3, "s1": 1, "s2": 1}


def test_a_copied_project_refuses_to_write_into_the_original(tmp_path: Path) -> None:
    original = tmp_path / "project"
    uri = _uri(original / "mlruns")
    tracker = tracking.start_run(experiment="demo", run_name="first", uri=uri)
    tracker.log_text("hello", artifact_file="note.txt")
    tracker.terminate(status="FINISHED")
    before = sorted(p.relative_to(original) for p in original.rglob("*") if "artifacts" in p.parts)

    copy = tmp_path / "copy"
    shutil.copytree(original, copy)
    copy_uri = f"sqlite:///{copy / 'mlruns' / 'mlflow.db'}"
    with pytest.raises(UserError, match=r"experiment 'demo' keeps its artifacts in .*project.*outside this store's folder"):
        tracking.start_run(experiment="demo", run_name="second", uri=copy_uri)
    with pytest.raises(UserError, match=f"run {tracker.run_id} keeps its artifacts in"):
        tracking.reopen_run(run_id=tracker.run_id, uri=copy_uri)
    after = sorted(p.relative_to(original) for p in original.rglob("*") if "artifacts" in p.parts)
    assert after == before  # nothing written into the original folder
    assert tracking.client(copy_uri).get_run(tracker.run_id).info.status == "FINISHED"  # nor reopened in the copy
    # a new experiment in the copy lives in the copy and works
    fresh = tracking.start_run(experiment="other", run_name="x", uri=copy_uri)
    fresh.log_text("ok", artifact_file="note.txt")
    fresh.terminate(status="FINISHED")
    assert list((copy / "mlruns" / "artifacts" / "other").rglob("note.txt"))
    # the original still works in place
    again = tracking.start_run(experiment="demo", run_name="second", uri=uri)
    again.terminate(status="FINISHED")


def test_training_run_logs_best_at_its_epoch_and_the_dataset(tmp_path_factory: pytest.TempPathFactory,
                                                             tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    world = train_world.tiny_world(tmp_path_factory)
    uri = train_world.shared_store_uri(tmp_path_factory)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    cfg = resolve_config(preset="tiny", overrides={"data.path": str(world), "train.batch_size": 8,
                                                   "data.num_points": 1024, "train.epochs": 2})
    out = execute_run(cfg, run_dir=tmp_path / "run", experiment="test-lineage", run_name="lineage")
    assert out.status == "FINISHED", out.error
    best_epoch = int(out.metrics["best_epoch"])
    val = dict(tracking.metric_history(out.run_id, "val/recall@1"))
    assert sorted(val) == [0, 1, 2]  # the per-epoch curve is unchanged
    assert tracking.metric_history(out.run_id, "best/val/recall@1") == [(best_epoch, val[best_epoch])]
    assert [s for s, _ in tracking.metric_history(out.run_id, "test/recall@1")] == [2]
    [ds] = tracking.run_datasets(out.run_id, uri=uri)
    assert ds["name"] == world.name and ds["digest"] == dataset_digest(world) and ds["context"] == "train"
    tags = _tags(uri, out.run_id)
    assert tags["mlflow.user"] and tags["mlflow.source.git.commit"] and tags["mlflow.source.name"]
    kind = tracking.client(uri).get_experiment_by_name("test-lineage").tags["mlflow.experimentKind"]
    assert kind == "custom_model_development"


def test_ui_links_open_the_model_training_view() -> None:
    assert tracking.experiment_page("http://127.0.0.1:5000/", "3") == (
        "http://127.0.0.1:5000/#/experiments/3/runs?workflowType=machine_learning")
    assert tracking.run_page("http://h:1", "3", "abc") == "http://h:1/#/experiments/3/runs/abc?workflowType=machine_learning"
    url = tracking.compare_page("http://h:1", "3", ["a", "b"])
    assert url.startswith("http://h:1/#/compare-runs?runs=%5B%22a%22%2C%20%22b%22%5D&experiments=%5B%223%22%5D")
    assert url.endswith("&workflowType=machine_learning")


@pytest.mark.slow  # a training run through the installed entry point (imports, one epoch)
def test_cli_system_metrics_flag_reaches_the_run(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> None:
    import os
    import sys

    world = train_world.tiny_world(tmp_path_factory)
    uri = _uri(tmp_path / "mlruns")
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL": "1",
           "OMP_NUM_THREADS": "1"}
    env.pop("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", None)
    exe = str(Path(sys.executable).parent / "i2ploc")
    done = subprocess.run([exe, "--system-metrics", "train", "-p", "tiny", "-d", str(world), "-e", "sm", "-q",
                           "--run-dir", str(tmp_path / "run"), "--set", "train.epochs=1", "--set", "train.batch_size=8",
                           "--set", "data.num_points=1024"], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    [run] = tracking.find_runs(experiment="sm", uri=uri)
    assert "system/cpu_utilization_percentage" in run.metrics, sorted(run.metrics)
    assert run.tags["mlflow.source.name"] == "i2ploc train"


def test_a_dataset_row_written_by_another_worker_at_the_same_moment_is_retried(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two workers' first runs of an experiment insert the same dataset row at once; the loser's
    insert fails on SQLite's UNIQUE constraint (seen in CI: the run ended FAILED). The retry links
    the run to the row the other wrote."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    tracker = tracking.start_run(experiment="race", run_name="r", tags={})
    real = tracker._client.log_inputs
    calls = []

    def first_loses(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            real(*args, **kwargs)  # the other worker's insert lands first ...
            raise RuntimeError("(sqlite3.IntegrityError) UNIQUE constraint failed: datasets.experiment_id")
        return real(*args, **kwargs)

    monkeypatch.setattr(tracker._client, "log_inputs", first_loses)
    tracking.log_dataset(tracker, name="d", path=tmp_path, digest="abc", context="train")
    assert len(calls) == 2
    assert [d["digest"] for d in tracking.run_datasets(tracker.run_id)] == ["abc"]
    tracker.terminate(status="FINISHED")
