"""`i2ploc study plan NAME --power`: the design's minimal detectable effect and seeds per row, up front."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from orchestrator.errors import UserError
from orchestrator.report.power import power_plan
from orchestrator.study import load_study, parse_study
from tests.cli_helpers import assert_one_error_line, run_i2ploc


def test_cpu_modules_with_a_given_seed_sd_prints_seeds_per_row(tmp_path: Path) -> None:
    """No runs in a fresh folder: --seed-sd 4.81 (cpu-modules' pooled SD in BENCHMARKS.md) plans 7 comparisons."""
    res = run_i2ploc("study", "plan", "cpu-modules", "--power", "--effect", "5", "--seed-sd", "4.81", cwd=tmp_path)
    assert res.code == 0, res.stderr
    out = " ".join(res.stdout.split())  # the terminal wraps long lines
    assert "Holm over 7 comparisons" in out and "seed SD 4.81 points from --seed-sd" in out
    needed = re.findall(r"seeds per row for power 0\.8 at 5 points: (\d+)", out)
    assert needed == ["25"] * 7  # the figure: ~25 seeds per row with Holm over 7 rows
    assert out.count("minimal detectable effect 25.2 points") == 7  # 3 seeds per row as planned
    assert not (tmp_path / "mlruns").exists()  # planning reads, never writes


def test_no_runs_and_no_seed_sd_is_one_line_exit_2(tmp_path: Path) -> None:
    res = run_i2ploc("study", "plan", "cpu-modules", "--power", cwd=tmp_path)
    line = assert_one_error_line(res, code=2, needle="--seed-sd")
    assert "no row has 2 finished seeds" in line


def test_power_plan_prefers_the_pilot_and_checks_its_inputs() -> None:
    from orchestrator import report as rp

    study = parse_study({"name": "p", "base": {"preset": "tiny"}, "seeds": [0, 1, 2], "baseline": "a",
                         "rows": {"a": {"model.saliency": False}, "b": {"model.saliency": True}}},
                        path=Path("studies/p.yaml"))
    values = {("a", 0): 0.40, ("a", 1): 0.44, ("a", 2): 0.42, ("b", 0): 0.50, ("b", 1): 0.50, ("b", 2): 0.56}
    results = [rp.RunResult(row=r.row, seed=r.seed, config_hash=r.config_hash, run_id="x", duration_s=None,
                            queries=None, metrics={"test/recall@1": values[(r.row, r.seed)]}) for r in study.runs]
    plan = power_plan(study, results=results, effect=5, seed_sd=1.0)
    import numpy as np

    ss = sum(np.var([values[(row, s)] for s in range(3)]) * 3 for row in ("a", "b"))
    assert plan.seed_sd == pytest.approx(np.sqrt(ss / 4) * 100) and "--seed-sd 1 not used" in plan.source
    (c,) = plan.comparisons
    assert c.row == "b" and c.seeds == 3 and c.seeds_needed is not None and c.power < 0.8
    with pytest.raises(UserError, match="--effect"):
        power_plan(study, results=results, effect=-1)
    demo = load_study("demo")
    without = type(demo)(**{**demo.__dict__, "spec": demo.spec.model_copy(update={"baseline": None})})
    with pytest.raises(UserError, match="no baseline"):
        power_plan(without, results=[])


def test_plan_of_a_study_with_a_seed_rule_shows_the_rounds(tmp_path: Path) -> None:
    """A fresh project: 0 rounds done, the first round trains the start seeds of every row."""
    import yaml

    (tmp_path / "studies").mkdir()
    (tmp_path / "studies" / "adaptive.yaml").write_text(yaml.safe_dump({
        "name": "adaptive", "base": {"preset": "tiny"}, "baseline": "none",
        "seeds": {"start": 3, "max": 16, "until": {"halfwidth": 3.0}},
        "rows": {"none": {"model.saliency": False}, "attn": {"model.saliency": True}}}, sort_keys=False))
    res = run_i2ploc("study", "plan", "adaptive", cwd=tmp_path)
    assert res.code == 0, res.stderr
    out = " ".join(res.stdout.split())
    assert "seed rule: start 3, +2 per round up to 16 seeds a row" in out and "rounds done: 0" in out
    assert "round 1 adds: none +3 (to 3), attn +3 (to 3)" in out
    assert "6 runs:" in out  # the plan table holds the first round's runs
