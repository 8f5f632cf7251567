"""`study run` as a scheduler and a terminal stop it, through the installed `i2ploc` with real workers:
SIGTERM / SIGHUP / Ctrl-C stop the workers after their current step (no orphan process), close the
launch KILLED, print one line with the resume command and exit 143 / 129 / 130; the next `study run`
resumes every run in its own MLflow run. Also: the plain log a piped run writes, and GPU masks."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import ENTRY_POINT, group_pids, run_i2ploc

from orchestrator import tags as T

STUDY = """\
name: {name}
base:
  preset: tiny
  data: {{path: {data}, num_points: 256}}
  train: {{epochs: {epochs}, batch_size: 2}}
  eval: {{diagnostics: false}}
seeds: [0]
baseline: a
rows:
  a: {{loss.euc_weight: 0}}
  b: {{loss.euc_weight: 1}}
"""


def _project(project: Path, prepared: Path, *, name: str, epochs: int) -> dict[str, str]:
    (project / "studies").mkdir(exist_ok=True)
    (project / "studies" / f"{name}.yaml").write_text(STUDY.format(name=name, data=prepared, epochs=epochs))
    return {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{project / 'mlruns' / 'mlflow.db'}",
            "OMP_NUM_THREADS": "1", "COLUMNS": "200"}


def _runs(project: Path, name: str):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{project / 'mlruns' / 'mlflow.db'}")
    exp = client.get_experiment_by_name(name)
    return client.search_runs([exp.experiment_id]) if exp else []


def _start_and_wait_for_training(project: Path, env: dict[str, str], name: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([str(ENTRY_POINT), "study", "run", name, "--workers", "2"], cwd=project, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            stdin=subprocess.DEVNULL)
    folders = project / "mlruns" / "checkpoints" / name
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:  # both runs past their first checkpoint
        if len(list(folders.glob("*/last.pt"))) == 2:
            break
        time.sleep(0.3)
    assert proc.poll() is None and len(list(folders.glob("*/last.pt"))) == 2, proc.communicate(timeout=30)
    time.sleep(1.0)  # inside an epoch
    return proc


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_signal_to_the_launcher_checkpoints_the_runs_and_leaves_no_orphan(
        project: Path, prepared: Path, sig: signal.Signals, code: int) -> None:
    name = f"sig{code}"
    env = _project(project, prepared, name=name, epochs=30)
    proc = _start_and_wait_for_training(project, env, name)
    try:
        os.kill(proc.pid, sig)  # the launcher only (`timeout`, systemd, a scheduler's first signal)
        t0 = time.time()
        out, err = proc.communicate(timeout=60)
        deadline = time.time() + 30
        while group_pids(proc.pid) and time.time() < deadline:
            time.sleep(0.2)
        assert not group_pids(proc.pid), "worker processes outlived the launcher"
        assert time.time() - t0 < 30
    finally:
        for pid in group_pids(proc.pid):
            os.kill(pid, signal.SIGKILL)
    assert proc.returncode == code, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    # the log (a start / epoch / end line per run, as piped output gets it), then one error line, last
    assert [ln for ln in lines if ln.startswith("error:")] == lines[-1:], err
    assert len(re.findall(r" end [ab] seed 0 \([0-9a-f]{12}\): preempted - stopped by " + sig.name, err)) == 2, err
    assert re.fullmatch(rf"error: study {name}: stopped by {sig.name}; .*resume with `i2ploc study run {name}`",
                        lines[-1]), lines[-1]
    runs = _runs(project, name)
    parents = [r for r in runs if r.data.tags.get(T.KIND) == T.LAUNCH_KIND]
    children = [r for r in runs if r.data.tags.get(T.KIND) != T.LAUNCH_KIND]
    assert [p.info.status for p in parents] == ["KILLED"]
    assert len(children) == 2 and all(c.info.status == "KILLED" for c in children)
    assert all(c.data.tags.get(T.PREEMPTED) == "1" for c in children)
    ids = {c.data.tags[T.CONFIG_HASH]: c.info.run_id for c in children}
    plan = run_i2ploc("study", "plan", name, cwd=project, env=env)
    assert plan.code == 0 and "2 pending" in plan.stdout, plan.stdout + plan.stderr  # resumable, not failed
    if sig != signal.SIGTERM:
        return
    # The same command resumes both runs, each in its own MLflow run, from where it stopped.
    again = run_i2ploc("study", "run", name, "--workers", "2", cwd=project, env=env, timeout=600)
    assert again.code == 0, again.stderr
    children = [r for r in _runs(project, name) if r.data.tags.get(T.KIND) != T.LAUNCH_KIND]
    assert {c.data.tags[T.CONFIG_HASH]: c.info.run_id for c in children} == ids
    assert all(c.info.status == "FINISHED" for c in children)
    assert re.findall(r"resuming after epoch [1-9]\d*", again.stderr), again.stderr


def test_ctrl_c_of_a_study_run_exits_130_with_one_line(project: Path, prepared: Path) -> None:
    name = "ctrlc"
    env = _project(project, prepared, name=name, epochs=30)
    proc = _start_and_wait_for_training(project, env, name)
    try:
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: the whole foreground group
        out, err = proc.communicate(timeout=60)
        deadline = time.time() + 30
        while group_pids(proc.pid) and time.time() < deadline:
            time.sleep(0.2)
        assert not group_pids(proc.pid)
    finally:
        for pid in group_pids(proc.pid):
            os.kill(pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert [ln for ln in lines if ln.startswith("error:")] == lines[-1:] == [
        f"error: interrupted; resume with `i2ploc study run {name}`"], err
    children = [r for r in _runs(project, name) if r.data.tags.get(T.KIND) != T.LAUNCH_KIND]
    assert len(children) == 2 and all(c.info.status == "KILLED" for c in children)


EPOCH_LINE = re.compile(
    r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d w[01] (?P<row>[ab]) seed 0 \([0-9a-f]{12}\) epoch (?P<k>\d)/3 "
    r"loss \d+\.\d{4} val R@1 \d\.\d{3} elapsed \d+:\d\d ETA (\d+:\d\d|\?)")


def test_a_piped_study_run_logs_every_epoch_on_one_line(project: Path, prepared: Path) -> None:
    name = "piped"
    _project(project, prepared, name=name, epochs=3)
    res = run_i2ploc("study", "run", name, "--workers", "2", cwd=project, env={"COLUMNS": "80"}, timeout=400)
    assert res.code == 0, res.stderr
    log = res.stdout + res.stderr
    assert "\x1b[" not in log  # no escape codes in a file
    epochs = [m.groupdict() for m in map(EPOCH_LINE.fullmatch, res.stderr.splitlines()) if m]
    assert sorted((e["row"], e["k"]) for e in epochs) == [(r, k) for r in "ab" for k in "123"], res.stderr
    assert len(re.findall(r" start [ab] seed 0 \([0-9a-f]{12}\): 3 epochs", res.stderr)) == 2
    assert len(re.findall(r" end [ab] seed 0 \([0-9a-f]{12}\): FINISHED in \d+:\d\d", res.stderr)) == 2
    summary = [ln for ln in res.stdout.splitlines() if ln.startswith(f"{name}: 2/2 runs finished")]
    assert len(summary) == 1 and "orchestration overhead" in summary[0]  # one line, not wrapped at 80 columns
    runs = [ln for ln in res.stdout.splitlines() if ln.startswith("run ")]
    assert len(runs) == 2 and all(re.search(r": FINISHED test R@1 \d\.\d{3} run [0-9a-f]{32}$", ln) for ln in runs)
    assert f"next: i2ploc report {name}" in res.stdout


def test_devices_are_indices_into_the_visible_gpus(project: Path, prepared: Path) -> None:
    _project(project, prepared, name="gpus", epochs=1)
    res = run_i2ploc("study", "run", "gpus", "--devices", "3", cwd=project, env={"CUDA_VISIBLE_DEVICES": "2,3"})
    assert res.code == 2 and res.err_lines == [
        "error: --devices 3: GPU 3 is not visible here; visible: 2 GPU(s) (CUDA_VISIBLE_DEVICES=2,3), indices 0-1"
    ], res.stderr
    res = run_i2ploc("study", "run", "gpus", "--devices", "0", cwd=project, env={"CUDA_VISIBLE_DEVICES": ""})
    assert res.code == 2 and "no GPU is visible" in res.stderr, res.stderr
    assert not (project / "mlruns" / "checkpoints").exists()  # refused before any worker started
    # Under CUDA_VISIBLE_DEVICES=2,3 the two workers get physical GPUs 2 and 3, never 0 or 1 (the GPUs
    # of someone else). No GPU here: torch sees none and the runs train on the CPU, recording their mask.
    res = run_i2ploc("study", "run", "gpus", "--workers", "2", "--devices", "0,1", cwd=project,
                     env={"CUDA_VISIBLE_DEVICES": "2,3"}, timeout=400)
    assert res.code == 0, res.stderr
    masks = {r.data.tags[T.CUDA_VISIBLE] for r in _runs(project, "gpus") if r.data.tags.get(T.KIND) != T.LAUNCH_KIND}
    assert masks and masks <= {"2", "3"}, masks
