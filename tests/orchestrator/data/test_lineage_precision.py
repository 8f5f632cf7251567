"""The precision a run trained in is part of its identity (issue 21 item 6): a finished run counts
as done only when the precision it recorded (tag i2ploc.precision) is what its config trains in on
this machine; a run without the tag counts as what it was tagged (it passes)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
from cli_helpers import run_i2ploc

from orchestrator import machine
from orchestrator import tags as T
from orchestrator.data.lineage import CurrentDigests


def _run(h: str, precision: str | None, device: str = "cpu (AMD EPYC)") -> SimpleNamespace:
    tags = {T.CONFIG_HASH: h, T.DEVICE: device, **({T.PRECISION: precision} if precision else {})}
    return SimpleNamespace(tags=tags, data_digest=None)


def test_a_run_counts_only_in_the_precision_its_config_trains_in_here(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("orchestrator.data.lineage.resolved_precision",
                        lambda setting, device=None: "bf16" if setting == "auto" else setting)  # an AMX CPU
    runs = CurrentDigests({}, precisions={"f": "fp32", "b": "bf16", "a": "auto"})
    assert runs.current_run(_run("f", "fp32")) and not runs.current_run(_run("f", "bf16"))
    assert runs.current_run(_run("b", "bf16")) and not runs.current_run(_run("b", "fp32"))
    assert runs.current_run(_run("a", "bf16")) and not runs.current_run(_run("a", "fp32"))
    assert runs.current_run(_run("f", None))  # recorded before the tag existed: as it was tagged
    assert runs.current_run(_run("other", "bf16"))  # a hash the study does not plan
    monkeypatch.setattr("orchestrator.data.lineage.resolved_precision", lambda setting, device=None: None)
    assert CurrentDigests({}, precisions={"a": "auto"}).current_run(_run("a", "fp32"))  # cannot tell: passes


def test_for_runs_reads_each_configs_precision() -> None:
    from orchestrator.config import config_hash, resolve_config

    cfgs = [resolve_config(preset="tiny"), resolve_config(preset="tiny", overrides={"train.precision": "bf16"})]
    runs = [SimpleNamespace(config_hash=config_hash(c), config=c) for c in cfgs]
    digests = CurrentDigests.for_runs(iter(runs))  # a generator is read once for both maps
    assert digests.precisions == {runs[0].config_hash: "fp32", runs[1].config_hash: "bf16"}
    assert set(digests.paths) == set(digests.precisions)
    assert not digests.current_run(_run(runs[0].config_hash, "bf16"))
    assert digests.current_run(_run(runs[1].config_hash, "bf16"))


def test_auto_on_this_cpu_is_what_a_run_here_resolves(monkeypatch: pytest.MonkeyPatch) -> None:
    # The launcher's torch-free answer and the training loop's own must agree on this machine.
    import torch

    from orchestrator.train.precision import resolve_precision

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    assert machine.visible_gpus() == 0
    assert machine.resolved_precision("auto") == resolve_precision("auto", device=torch.device("cpu"))
    assert machine.resolved_precision("fp32") == "fp32" and machine.resolved_precision("bf16") == "bf16"
    for flag, expected in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(machine, "cpu_has_native_bf16", lambda flag=flag: flag)
        assert machine.resolved_precision("auto") == expected


def test_auto_is_judged_on_the_kind_of_device_the_run_recorded(monkeypatch: pytest.MonkeyPatch) -> None:
    assert machine.device_kind("cuda:0 (NVIDIA H100 80GB HBM3)") == "cuda"
    assert machine.device_kind("cpu (AMD EPYC)") == "cpu" and machine.device_kind("cpu") == "cpu"
    assert machine.device_kind(None) is None and machine.device_kind("mps") is None
    runs = CurrentDigests({}, precisions={"a": "auto"})
    # a machine without GPUs (a login node reading a cluster's store): a GPU run cannot be judged here
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    monkeypatch.setattr(machine, "cpu_has_native_bf16", lambda: False)
    assert machine.resolved_precision("auto", device="cuda") is None
    assert runs.current_run(_run("a", "bf16", device="cuda:0 (NVIDIA H100)"))
    assert not runs.current_run(_run("a", "bf16", device="cpu (AMD EPYC)"))  # this CPU trains it in fp32
    # a GPU machine whose GPU takes bf16: its GPU runs by the GPU, its `--devices cpu` runs by its CPU
    monkeypatch.setattr(machine, "visible_gpus", lambda: 1)
    monkeypatch.setattr(machine, "gpu_supports_bf16", lambda: True)
    runs = CurrentDigests({}, precisions={"a": "auto"})
    assert runs.current_run(_run("a", "bf16", device="cuda:0 (NVIDIA H100)"))
    assert not runs.current_run(_run("a", "fp32", device="cuda:0 (NVIDIA H100)"))
    assert runs.current_run(_run("a", "fp32", device="cpu (AMD EPYC)"))
    assert not runs.current_run(_run("a", "bf16", device="cpu (AMD EPYC)"))
    assert machine.resolved_precision("auto") == "bf16"  # no device recorded: this machine's default, the GPU


STUDY = """\
name: pr
description: precision identity
base: {{preset: tiny, data: {{path: {data}}}, train: {{epochs: 1, batch_size: 2}}}}
seeds: [0]
rows:
  a: {{}}
"""


@pytest.mark.slow  # an MLflow store and one `i2ploc study plan` per case (~10-20 s each on a loaded machine)
@pytest.mark.parametrize(("recorded", "done"), [("bf16", False), ("fp32", True), (None, True)])
def test_plan_counts_a_finished_run_only_in_the_configs_precision(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, recorded: str | None, done: bool) -> None:
    """Through the installed i2ploc: a FINISHED run of the tiny (fp32) config that trained in bf16
    leaves its config pending, with a warning; in fp32, or untagged (an older store), it is done."""
    from cli_helpers import make_prepared

    from orchestrator import tracking
    from orchestrator.study import load_study

    project = tmp_path / "proj"
    (project / "studies").mkdir(parents=True)
    path = project / "studies" / "pr.yaml"
    path.write_text(STUDY.format(data=make_prepared(tmp_path / "data")))
    [planned] = load_study(path).unique_runs()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{project / 'mlruns' / 'mlflow.db'}")  # run_i2ploc's store
    tags = {T.CONFIG_HASH: planned.config_hash, T.KIND: T.TRAIN_KIND, T.ROW: "a", T.SEED: "0",
            **({T.PRECISION: recorded} if recorded else {})}
    tracker = tracking.start_run(experiment="pr", run_name="a seed=0", tags=tags, parent_run_id=None)
    tracker.terminate(status="FINISHED")
    plan = run_i2ploc("study", "plan", "pr", cwd=project)
    shown = " ".join(plan.stdout.split())
    assert plan.code == 0, plan.stderr
    assert ("1 done" in shown) is done and ("1 pending" in shown) is not done, shown
    assert ("in another precision" in plan.stderr) is not done, plan.stderr
