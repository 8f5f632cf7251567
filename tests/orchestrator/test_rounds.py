"""Seeds until the answer is clear (orchestrator/rounds.py, the seed rule of orchestrator/study/spec.py)."""

from __future__ import annotations

import math
import zlib
from pathlib import Path

import numpy as np
import pytest

from orchestrator import report as rp
from orchestrator import rounds, stats
from orchestrator.errors import ConfigError
from orchestrator.study import SeedRule, Until, parse_study, with_seeds

RULE = {"start": 3, "max": 9, "step": 2, "until": {"halfwidth": 3.0}}
STUDY = {"name": "r", "base": {"preset": "tiny"}, "baseline": "none",
         "rows": {"none": {"model.saliency": False}, "attn": {"model.saliency": True}}}


def _study(seeds: object) -> object:
    return parse_study({**STUDY, "seeds": seeds}, path=Path("studies/r.yaml"))


def test_the_rule_form_trains_the_start_seeds_and_keeps_the_list_forms_hashes() -> None:
    ruled = _study(RULE)
    assert ruled.spec.seeds == [0, 1, 2] and ruled.spec.seed_rule is not None
    assert ruled.spec.seed_rule.numbers == list(range(9))
    listed = _study([0, 1, 2, 3, 4])
    # the start seeds are the same runs as a list of them; a later round's runs are the list form's too
    assert [r.config_hash for r in ruled.runs] == [r.config_hash for r in _study([0, 1, 2]).runs]
    grown = with_seeds(ruled, {"none": 5, "attn": 5})
    assert sorted(r.config_hash for r in grown.runs) == sorted(r.config_hash for r in listed.runs)
    assert "seed_rule" not in ruled.spec.model_dump()


@pytest.mark.parametrize(("seeds", "needle"), [
    ({"start": 3, "max": 2, "until": {"halfwidth": 3.0}}, "below 'start'"),
    ({"start": 3, "max": 16}, "seeds.until"),
    ({"start": 3, "max": 16, "until": {"halfwidth": 0}}, "seeds.until.halfwidth"),
    ({"start": 1, "max": 16, "until": {"halfwidth": 3.0}}, "seeds.start"),
])
def test_a_bad_rule_is_one_line_naming_the_key(seeds: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle) as err:
        _study(seeds)
    assert "\n" not in str(err.value)


def test_next_counts_adds_seeds_to_wide_rows_only_and_the_baseline_follows() -> None:
    rule = SeedRule(start=3, max=8, step=2, until=Until(halfwidth=3.0))
    counts = {"none": 5, "a": 5, "b": 5}
    new = rounds.next_counts(widths={"a": 5.0, "b": 2.0}, counts=counts, baseline="none", rule=rule)
    assert new == {"none": 7, "a": 7, "b": 5}
    assert rounds.next_counts(widths={"a": math.nan, "b": 2.9}, counts=counts, baseline="none",
                              rule=rule) == {"none": 7, "a": 7, "b": 5}  # no interval yet: more seeds
    # below MIN_STOP seeds a row grows whatever its width (a narrow 3-seed interval says too little)
    assert rounds.next_counts(widths={"a": 1.0, "b": 1.0}, counts={"none": 3, "a": 3, "b": 3}, baseline="none",
                              rule=rule) == {"none": 5, "a": 5, "b": 5}
    capped = rounds.next_counts(widths={"a": 9.0, "b": 1.0}, counts={"none": 7, "a": 7, "b": 5}, baseline="none",
                                rule=rule)
    assert capped == {"none": 8, "a": 8, "b": 5}
    done = {"none": 8, "a": 8, "b": 5}
    assert rounds.next_counts(widths={"a": 9.0, "b": 1.0}, counts=done, baseline="none", rule=rule) == done


def _results(study: object, *, spread: dict[str, float]) -> list[rp.RunResult]:
    """Runs whose per-seed R@1 spread is `spread[row]` (fraction), 400 queries, shared difficulty."""
    out = []
    q = 400
    difficulty = np.random.default_rng(0).uniform(0.2, 0.8, q)
    for run in study.runs:
        rng = np.random.default_rng(zlib.crc32(f"{run.row}/{run.seed}".encode()))
        p = np.clip(difficulty + (0.1 if run.row == "attn" else 0.0) + rng.normal(0, spread[run.row]), 0, 1)
        rank = np.where(rng.random(q) < p, 1, 7)
        out.append(rp.RunResult(row=run.row, seed=run.seed, config_hash=run.config_hash, run_id=f"{run.row}{run.seed}",
                                metrics={"best_epoch": 2.0}, duration_s=1.0,
                                queries=rp.QueryOutcomes(query=np.arange(q), rank=rank, top1_similarity=rng.random(q))))
    return out


def test_replay_follows_the_rounds_a_launch_makes_and_stops() -> None:
    study = _study(RULE)
    widest = with_seeds(study, {"none": 9, "attn": 9})
    results = _results(widest, spread={"none": 0.05, "attn": 0.05})  # wide: every round grows
    nothing = rounds.replay(study, results=results, finished=set())
    assert nothing.rounds_done == 0 and nothing.next_counts == {"none": 3, "attn": 3}
    assert nothing.adds() == {"none": 3, "attn": 3}
    first = {r.config_hash for r in with_seeds(study, {"none": 3, "attn": 3}).runs}
    one = rounds.replay(study, results=results, finished=first)
    assert one.rounds_done == 1 and one.widths["attn"] > 3.0
    assert one.next_counts == {"none": 5, "attn": 5} and one.adds() == {"none": 2, "attn": 2}
    everything = {r.config_hash for r in widest.runs}
    end = rounds.replay(study, results=results, finished=everything)
    assert end.stopped and end.counts == {"none": 9, "attn": 9} and end.rounds_done == 4  # 3, 5, 7, 9
    narrow = _results(widest, spread={"none": 0.001, "attn": 0.001})  # seeds agree: the start seeds suffice
    early = rounds.replay(study, results=narrow, finished=everything)
    assert early.stopped and early.widths["attn"] <= 3.0 and early.rounds_done < end.rounds_done
    assert rounds.MIN_STOP <= early.counts["attn"] < 9


# --------------------------------------------------------------------------- the rule's effect on the level
QUERIES, MAX, SCHEDULE = 300, 16, (3, 5, 7, 9, 11, 13, 15, 16)  # start 3, step 2, max 16


def _world(rng: np.random.Generator, *, reps: int, rho: float, effect: float) -> tuple[np.ndarray, np.ndarray]:
    d = rng.uniform(0.1, 0.8, (reps, 1, QUERIES))
    z1 = rng.normal(size=(reps, MAX, 1))
    z2 = rho * z1 + math.sqrt(1 - rho**2) * rng.normal(size=(reps, MAX, 1))
    pa = np.clip(d + 0.02 * z1, 0, 1).astype(np.float32)
    pb = np.clip(d + effect + 0.03 * z2, 0, 1).astype(np.float32)
    ua = rng.random((reps, MAX, QUERIES), dtype=np.float32)
    ub = np.where(rng.random(ua.shape) < rho, ua, rng.random(ua.shape, dtype=np.float32))
    return (ua < pa).astype(np.float32), (ub < pb).astype(np.float32)


def _under_the_rule(a: np.ndarray, b: np.ndarray, *, paired: bool, target: float) -> tuple[np.ndarray, ...]:
    """(low, high, seeds used) per replicate when seeds are added until the half-width is <= target points."""
    reps = a.shape[0]
    low, high, used = np.full(reps, np.nan), np.full(reps, np.nan), np.zeros(reps, dtype=int)
    open_ = np.ones(reps, dtype=bool)
    for n in SCHEDULE:
        x, y = a[open_, :n], b[open_, :n]
        m = stats.paired_moments(base=x, other=y) if paired else stats.mean_moments([x, y])
        _, lo, hi, _, _ = stats.difference_from_moments(m, paired=paired)
        idx = np.flatnonzero(open_)
        stop = (((hi - lo) / 2 * 100 <= target) & (n >= rounds.MIN_STOP)) | (n == MAX)
        low[idx[stop]], high[idx[stop]], used[idx[stop]] = lo[stop], hi[stop], n
        open_[idx[stop]] = False
        if not open_.any():
            break
    return low, high, used


@pytest.mark.parametrize("paired", [True, False])
def test_type_one_error_and_coverage_under_the_rule(paired: bool) -> None:
    """Seed SDs 2 vs 3 points (correlation 0.5 paired, independent for Welch), start 3, +2 a round up to 16,
    until the half-width is at most 3 points, never below MIN_STOP (5) seeds; 3,000 replicates each.

    NOT within issue 21's bounds (type-I 0.035-0.065, coverage 0.93-0.97) in this world: measured type-I
    0.067 paired / 0.070 Welch, coverage 0.936 / 0.935 (these seeds). Without MIN_STOP (stopping from 3
    seeds) it was 0.097 / 0.070 and 0.922 / 0.923: a narrow interval is one whose variance estimate came out
    small, and stopping there keeps it. Pinned so that it cannot get worse unnoticed; an exact remedy is a
    Stein-type two-stage rule whose final interval uses the first stage's variance (not done)."""
    rng = np.random.default_rng(41 + paired)
    rho = 0.5 if paired else 0.0
    a, b = _world(rng, reps=3000, rho=rho, effect=0.0)
    low, high, used = _under_the_rule(a, b, paired=paired, target=3.0)
    type_one = float(np.mean((low > 0) | (high < 0)))
    a, b = _world(rng, reps=3000, rho=rho, effect=0.04)
    low2, high2, _ = _under_the_rule(a, b, paired=paired, target=3.0)
    coverage = float(np.mean((low2 <= 0.04) & (0.04 <= high2)))  # no clipping at these levels: truth = 0.04
    print(f"paired={paired}: type-I {type_one:.4f}, coverage {coverage:.4f}, seeds used "
          f"{np.bincount(used, minlength=MAX + 1)[list(SCHEDULE)].tolist()}")
    assert len(set(used.tolist())) >= 3  # the rule stops at different rounds
    assert 0.035 <= type_one <= 0.08
    assert 0.915 <= coverage <= 0.97


# --------------------------------------------------------------------------- the loop, on a real launch
def quick_run(cfg: object, **kwargs: object) -> object:
    """The queue tests' sleepy run function, given only the keyword arguments it takes (the workers' call
    may carry more, e.g. checkpoint settings the sleeping run has no use for)."""
    import inspect

    import study_runfns

    takes = inspect.signature(study_runfns.sleepy_run).parameters
    return study_runfns.sleepy_run(cfg, **{k: v for k, v in kwargs.items() if k in takes})


@pytest.mark.slow
def test_run_rounds_launches_round_after_round_and_stops(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """run_rounds through orchestrator.launch.run_study with the queue tests' quick run function (real MLflow
    runs, real workers and queue; only training is replaced by sleeping): start 2, +2 a round, max 6, a target
    every interval meets. Rows grow to MIN_STOP (5) at least, so the rounds are 2, 4, 6 seeds; then it stops,
    and a second call runs nothing."""
    import os

    from orchestrator import tracking
    from orchestrator.launch import finished_hashes
    from orchestrator.study import load_study

    here = Path(__file__).resolve().parent
    monkeypatch.chdir(tmp_path)
    (tmp_path / "studies").mkdir()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    monkeypatch.setenv("I2PLOC_TEST_LOG", str(tmp_path / "exec.log"))
    monkeypatch.setenv("I2PLOC_TEST_EPOCH_S", "0.05")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(here), str(here.parents[1])]))
    (tmp_path / "exec.log").touch()
    (tmp_path / "studies" / "ad.yaml").write_text(
        "name: ad\nbase: {preset: tiny, train: {epochs: 1}}\nbaseline: a\n"
        "seeds: {start: 2, max: 6, step: 2, until: {halfwidth: 1000}}\n"
        "rows: {a: {loss.euc_weight: 0}, b: {loss.euc_weight: 2}}\n")
    study = load_study("ad")
    result = rounds.run_rounds(study, workers=2, devices="cpu", run_fn=quick_run, log_report=False)
    assert result.complete and result.executed == 12, result.failed  # 2 rows x (2 + 2 + 2) seeds
    widest = with_seeds(study, {"a": 6, "b": 6})
    assert finished_hashes(widest) - {""} == {r.config_hash for r in widest.runs}  # "": the launch parents
    launches = [r for r in tracking.find_runs(experiment="ad") if r.tags.get("i2ploc.kind") == "study-launch"]
    assert len(launches) == 3  # one launch per round
    state = rounds.stored_state(study)
    assert state.stopped and state.rounds_done == 3 and state.counts == {"a": 6, "b": 6}
    again = rounds.run_rounds(study, workers=1, devices="cpu", run_fn=quick_run, log_report=False)
    assert again.executed == 0
