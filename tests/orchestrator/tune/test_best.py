"""orchestrator.tune.best: `tune best` and `--write-row` through the CLI."""

from __future__ import annotations

from pathlib import Path

import pytest
from tune_cases import RUN_FN, write_study
from typer.testing import CliRunner

from orchestrator import tune as tn
from orchestrator.study import load_study


def test_cli_tune_and_best_write_row(env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import orchestrator.preflight
    import orchestrator.runner
    from orchestrator.cli.main import app

    # the stand-in run function in this process (the session's one CPU worker runs here); it reads no dataset
    monkeypatch.setattr(orchestrator.runner, "execute_run", RUN_FN)
    monkeypatch.setattr(orchestrator.preflight, "check_runs", lambda *args, **kwargs: None)

    path = write_study(env, name="cc", n_trials=4, epochs=2, pruner="none")
    before = path.read_text()
    runner = CliRunner()
    r = runner.invoke(app, ["tune", "run", str(path), "--n-trials", "4", "-q"])
    assert r.exit_code == 0, r.output
    assert "tune:cc:full: 4 trials" in r.output
    r = runner.invoke(app, ["tune", "best", str(path)])
    assert r.exit_code == 0, r.output
    best = tn.best_params(load_study(path))[0]
    assert f"best trial {best.number}" in r.output and "euc_weight" in r.output
    r = runner.invoke(app, ["tune", "best", str(path), "--write-row", "full-tuned"])
    assert r.exit_code == 0, r.output
    after = path.read_text()
    assert after.startswith(before.split("# the search")[0].rstrip("\n"))  # head of the file unchanged
    assert "# the baseline" in after and "# the search" in after  # comments kept
    study = load_study(path)
    assert list(study.rows) == ["none", "full", "full-tuned"]
    cfg = study.runs_of("full-tuned")[0].config
    for k, v in best.params.items():
        section, name = k.split(".")
        assert getattr(getattr(cfg, section), name) == pytest.approx(v)
    assert [r.seed for r in study.runs_of("full-tuned")] == [0, 1]  # the reporting seeds
    r = runner.invoke(app, ["tune", "best", str(path), "--write-row", "full-tuned"])
    assert r.exit_code != 0 and "exists already" in str(r.exception or r.output)
