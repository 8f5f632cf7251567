"""Ctrl-C through the installed entry point: exit 130 and one line saying how to resume."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import ENTRY_POINT


@pytest.mark.slow  # a real training run is started (torch, MLflow) and interrupted mid-way
def test_ctrl_c_of_train_exits_130_with_the_resume_command(project: Path, prepared: Path) -> None:
    run_dir = project / "run"
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{project / 'mlruns' / 'mlflow.db'}",
           "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [str(ENTRY_POINT), "train", "--data", str(prepared), "--run-dir", str(run_dir), "-q",
         "--set", "train.epochs=200", "--set", "train.batch_size=2", "--set", "data.num_points=256",
         "--set", "eval.diagnostics=false"],
        cwd=project, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not (run_dir / "last.pt").is_file() and proc.poll() is None:
            time.sleep(0.5)
        assert (run_dir / "last.pt").is_file(), proc.communicate(timeout=5)
        time.sleep(1.0)
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends to the foreground group
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    match = re.fullmatch(r"error: interrupted; resume with `i2ploc train --resume ([0-9a-f]{32})`", lines[0])
    assert match, lines[0]
