"""`-s/--set key=value` on `study show|plan|run|work`, `tune run|best`, `demo` and `report`, through the
installed `i2ploc`: a bad override is one line, exit 2, nothing written; a good one changes the
planned configs (other config hashes), on top of every row's own overrides."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import pytest
from cli_helpers import assert_one_error_line, run_i2ploc

from orchestrator.config import config_hash, resolve_config

STUDY = """\
name: st
description: --set tests
base: {{preset: tiny, data: {{path: {data}}}, train: {{epochs: 1, batch_size: 2}}}}
seeds: [0]
baseline: a
rows:
  a: {{loss.euc_weight: 0}}
  b: {{loss.euc_weight: 2, train.epochs: 3}}
tune:
  objective: val/recall@1
  n_trials: 2
  rows: [b]
  seeds: [1000]
  space:
    loss.temperature: {{low: 0.02, high: 0.5, log: true}}
"""


@pytest.fixture
def proj(project: Path, prepared: Path) -> Path:
    (project / "studies").mkdir()
    (project / "studies" / "st.yaml").write_text(STUDY.format(data=prepared))
    return project


def _snapshot(folder: Path) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(folder.rglob("*"))}


@pytest.mark.parametrize("argv, needle", [
    (("study", "run", "st", "--set", "loss.nope=1"), "unknown key 'loss.nope'"),
    (("study", "run", "st", "-s", "train.epochs=-1"), "train.epochs"),
    (("study", "run", "st", "--set", "novalue"), "expected key=value"),
    (("study", "run", "st", "--set", "train.seed=3"), "seeds come from the study's 'seeds' list"),
    (("study", "run", "st", "--set", "preset=paper"), "base.preset"),
    (("study", "work", "st", "--storage", "q.journal", "--set", "model.saliency=maybe"), "model.saliency"),
    (("study", "plan", "st", "--set", "train.epochz=2"), "'train.epochz'"),
    (("tune", "run", "st", "--set", "loss.temperature=0.1"), "--set loss.temperature: a key the search space"),
    (("tune", "run", "st", "--set", "loss.nope=1"), "unknown key 'loss.nope'"),
    (("demo", "--set", "loss.nope=1"), "unknown key 'loss.nope'"),
    (("report", "st", "--set", "loss.nope=1"), "unknown key 'loss.nope'"),
], ids=["run-unknown-key", "run-bad-value", "run-no-value", "run-seed", "run-preset", "work-bad-value",
        "plan-unknown-key", "tune-sampled-key", "tune-unknown-key", "demo-unknown-key", "report-unknown-key"])
def test_a_bad_set_is_one_line_exit_2_and_writes_nothing(proj: Path, argv: tuple[str, ...], needle: str) -> None:
    before = _snapshot(proj)
    res = run_i2ploc(*argv, cwd=proj)
    assert_one_error_line(res, code=2, needle=needle)
    assert _snapshot(proj) == before  # no mlruns/, no queue journal, no data/demo


def _planned(stdout: str) -> dict[tuple[str, str], str]:
    """(row, seed) -> config hash from the `study plan` table."""
    return {(m[1], m[2]): m[3] for m in re.finditer(r"│ (\w+)\s+│\s+(\d+) │ ([0-9a-f]{12}) │", stdout)}


def test_set_changes_the_planned_configs_on_top_of_each_row(proj: Path, prepared: Path) -> None:
    plain = run_i2ploc("study", "plan", "st", cwd=proj)
    changed = run_i2ploc("study", "plan", "st", "--set", "train.epochs=2", "-s", "loss.temperature=0.2", cwd=proj)
    assert plain.code == 0 and changed.code == 0, plain.stderr + changed.stderr
    base = {"data.path": str(prepared), "train.epochs": 1, "train.batch_size": 2, "train.seed": 0}
    rows = {"a": {"loss.euc_weight": 0}, "b": {"loss.euc_weight": 2, "train.epochs": 3}}
    set_ = {"train.epochs": 2, "loss.temperature": 0.2}
    expect_plain = {(r, "0"): config_hash(resolve_config(preset="tiny", overrides={**base, **o})) for r, o in rows.items()}
    # the --set comes after the row's own overrides: row b's train.epochs=3 becomes 2 as well
    expect_set = {(r, "0"): config_hash(resolve_config(preset="tiny", overrides={**base, **o, **set_}))
                  for r, o in rows.items()}
    assert _planned(plain.stdout) == expect_plain
    assert _planned(changed.stdout) == expect_set
    assert set(expect_set.values()).isdisjoint(expect_plain.values())
    shown = run_i2ploc("study", "show", "st", "--set", "train.epochs=2", cwd=proj)
    assert shown.code == 0 and "train.epochs=2" in " ".join(shown.stdout.split())


def test_report_with_a_set_of_no_runs_names_the_command_that_makes_them(proj: Path) -> None:
    res = run_i2ploc("report", "st", "--set", "loss.euc_weight=5", cwd=proj)
    assert_one_error_line(res, code=2, needle="run `i2ploc study run st --set loss.euc_weight=5`")


def test_report_and_plan_in_a_project_without_a_store_create_none(proj: Path) -> None:
    # Read commands must not write: opening the default SQLite store would create mlruns/mlflow.db.
    res = run_i2ploc("report", "st", cwd=proj)
    assert_one_error_line(res, code=2, needle="has no finished runs")
    assert run_i2ploc("study", "plan", "st", cwd=proj).code == 0
    assert not (proj / "mlruns").exists()
