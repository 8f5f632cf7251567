"""`i2ploc study list / show / plan` and the live view of `study run` (orchestrator.cli.study, orchestrator.launch)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from study_cases import BASE
from typer.testing import CliRunner

from orchestrator.cli.main import app
from orchestrator.study import load_study


# ----------------------------------------------------------------------------- CLI
@pytest.fixture
def cli_ws(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    (tmp_path / "studies").mkdir()
    (tmp_path / "studies" / "t.yaml").write_text(yaml.safe_dump(BASE))
    return tmp_path


def _text(result) -> str:
    return re.sub(r"\s+", " ", result.output)


def test_cli_list_show_plan(cli_ws: Path) -> None:
    runner = CliRunner()
    listed = runner.invoke(app, ["study", "list"])
    assert listed.exit_code == 0 and "t" in listed.output and "paper-modules" in listed.output
    shown = runner.invoke(app, ["study", "show", "t"])
    s = load_study("t")
    assert shown.exit_code == 0 and all(r.config_hash in shown.output for r in s.runs)
    planned = runner.invoke(app, ["study", "plan", "t"])
    assert planned.exit_code == 0, planned.output
    assert "4 runs: 0 done, 0 running, 0 failed, 4 pending" in _text(planned)
    assert not (cli_ws / "mlruns" / "queue").exists()  # planning writes no queue


def test_cli_unknown_study_is_exit_2(cli_ws: Path, monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    from orchestrator.cli.main import main

    monkeypatch.setattr("sys.argv", ["i2ploc", "study", "plan", "nope"])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "no study named 'nope'" in re.sub(r"\s+", " ", err) and "Traceback" not in err


def test_live_view_shows_counts_and_each_workers_run() -> None:
    import time

    from rich.console import Console

    from orchestrator.cli.study import status_view
    from orchestrator.launch import Snapshot, WorkerView

    snap = Snapshot(study="t", total=4, done=1, running=1, pending=2, started=time.time() - 5,
                    workers={0: WorkerView(device="cpu", row="Attn", seed=1, config_hash="abc123", epoch=2, epochs=4,
                                           batch=4, batches=8, started=time.time() - 25, state="running"),
                             1: WorkerView(device="0", state="idle")},
                    last_events=["none seed 0 (ffff): FINISHED"])
    console = Console(width=160, record=True)
    console.print(status_view(snap))
    text = console.export_text()
    assert "done 1" in text and "running 1" in text and "pending 2" in text and "of 4" in text
    # 2 epochs done, the third half-way: its step progress, and the ETA from this pace (25 s for 2.5 epochs)
    assert "Attn seed 1 (abc123)" in text and "epoch 3/4 batch 4/8" in text and "idle" in text
    assert "0:25" in text and "0:15" in text  # elapsed, ETA
    assert "FINISHED" in text
