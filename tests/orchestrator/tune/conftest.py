"""The `env` fixture of the tuning tests: a workspace with its own MLflow store and journal."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
TESTS = HERE.parent  # tests/orchestrator: train_world for the real-run test
REPO = HERE.parents[2]
if str(TESTS) not in sys.path:  # tune_runfns (the tests' run function) lives beside the other run functions
    sys.path.insert(0, str(TESTS))


@pytest.fixture
def env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """cwd = tmp_path (mlruns/ and its journal land there), MLflow on a SQLite file in tmp_path."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    monkeypatch.setenv("I2PLOC_TEST_LOG", str(tmp_path / "epochs.log"))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(HERE), str(TESTS), str(REPO), os.environ.get("PYTHONPATH", "")]))
    for path in (HERE, TESTS):
        if str(path) not in sys.path:
            monkeypatch.syspath_prepend(str(path))
    return tmp_path
