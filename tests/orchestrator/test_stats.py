"""orchestrator.stats against hand computations, scipy and a simulation of seeds x queries."""

from __future__ import annotations

import math
from math import comb

import numpy as np
import pytest
from scipy import stats as sps

from orchestrator import stats


def test_summarize_matches_numpy_and_drops_nan() -> None:
    vals = [0.61, 0.64, 0.70, float("nan")]
    s = stats.summarize(vals)
    arr = np.array(vals[:3])
    assert s.n == 3 and s.mean == pytest.approx(arr.mean()) and s.std == pytest.approx(arr.std(ddof=1))


def test_summarize_single_value_has_no_spread() -> None:
    s = stats.summarize([0.5])
    assert s.n == 1 and s.mean == 0.5 and math.isnan(s.std)


def test_mcnemar_exact_by_hand() -> None:
    # 2 queries only b gets right, 8 only a: p = 2 * P(X <= 2), X ~ Bin(10, 0.5)
    a = np.array([1] * 8 + [0] * 2 + [1] * 30 + [0] * 10, dtype=bool)
    b = np.array([0] * 8 + [1] * 2 + [1] * 30 + [0] * 10, dtype=bool)
    hand = 2 * sum(comb(10, k) for k in range(3)) / 2**10
    assert stats.mcnemar_exact(a=a, b=b) == pytest.approx(hand)
    assert stats.mcnemar_exact(a=a, b=b) == pytest.approx(sps.binomtest(2, 10, 0.5).pvalue)


def test_mcnemar_without_discordant_pairs_is_one() -> None:
    a = np.array([1, 0, 1], dtype=bool)
    assert stats.mcnemar_exact(a=a, b=a.copy()) == 1.0


def test_mcnemar_needs_paired_shapes() -> None:
    with pytest.raises(ValueError, match="paired"):
        stats.mcnemar_exact(a=np.ones(3), b=np.ones(4))


def test_holm_by_hand() -> None:
    p = [0.01, 0.04, 0.03, 0.5]
    # sorted: 0.01*4=0.04, 0.03*3=0.09, 0.04*2=0.08 -> max(0.09, 0.08)=0.09, 0.5*1=0.5
    assert stats.holm(p) == pytest.approx([0.04, 0.09, 0.09, 0.5])


def test_holm_leaves_nan_out_of_the_family() -> None:
    out = stats.holm([0.02, float("nan"), 0.04])
    assert math.isnan(out[1]) and out[0] == pytest.approx(0.04) and out[2] == pytest.approx(0.04)


def test_mean_interval_one_seed_is_the_normal_interval_of_a_proportion() -> None:
    rng = np.random.default_rng(0)
    big = (rng.random(2000) < 0.6).astype(float)
    iv = stats.seed_query_interval(samples=big[None])
    se = math.sqrt(big.var(ddof=1) / big.size)
    assert iv.value == pytest.approx(big.mean()) and not iv.seed_variance
    assert (iv.low, iv.high) == pytest.approx((big.mean() - 1.96 * se, big.mean() + 1.96 * se), rel=1e-3)


def test_bootstrap_moments_match_the_closed_form_of_the_mean() -> None:
    rng = np.random.default_rng(1)
    x = (rng.random((3, 400)) < rng.uniform(0.2, 0.8, 400)).astype(float)
    closed = stats.mean_moments([x])
    boot = stats.bootstrap_moments([x], statistic=lambda a: float(a.mean()), n_boot=3000, seed=0)
    assert boot.seed_values[0] == pytest.approx(closed.seed_values[0])
    assert boot.query_var[0] == pytest.approx(closed.query_var[0], rel=0.1)
    assert boot.seed_query_var[0] == pytest.approx(closed.seed_query_var[0], rel=0.1)
    iv_closed = stats.seed_query_interval(samples=x)
    iv_boot = stats.seed_query_interval(samples=x, statistic=lambda a: float(a.mean()), n_boot=3000)
    assert iv_boot.high - iv_boot.low == pytest.approx(iv_closed.high - iv_closed.low, rel=0.1)


def test_identical_seeds_do_not_shrink_the_interval() -> None:
    """The old two-stage bootstrap resampled queries per seed: k copies of one seed narrowed it by 1/sqrt(k)."""
    rng = np.random.default_rng(2)
    one = (rng.random(300) < 0.5).astype(float)
    single = stats.seed_query_interval(samples=one[None])
    copies = stats.seed_query_interval(samples=np.stack([one] * 4))
    assert copies.high - copies.low >= 0.95 * (single.high - single.low)


def test_seeds_that_disagree_widen_the_interval() -> None:
    rng = np.random.default_rng(0)
    same = np.stack([(rng.random(300) < 0.6).astype(float) for _ in range(3)])
    spread = np.stack([(rng.random(300) < p).astype(float) for p in (0.4, 0.6, 0.8)])
    w_same = stats.seed_query_interval(samples=same)
    w_spread = stats.seed_query_interval(samples=spread)
    assert w_spread.high - w_spread.low > 3 * (w_same.high - w_same.low)


def test_difference_of_a_nonlinear_statistic_uses_the_shared_bootstrap() -> None:
    rng = np.random.default_rng(4)
    a = (rng.random((3, 300)) < 0.4).astype(float)
    b = (rng.random((3, 300)) < 0.7).astype(float)
    def median_like(x: np.ndarray) -> float:
        return float(np.mean(x) ** 2)
    for paired, test in ((False, stats.WELCH_T), (True, stats.PAIRED_T)):
        c = stats.difference(base=a, other=b, statistic=median_like, n_boot=300, paired=paired)
        assert c.test == test and c.p_value < 0.01 and c.low < c.delta < c.high
        same = stats.difference(base=a, other=a.copy(), statistic=median_like, n_boot=300, paired=paired)
        assert same.delta == 0 and same.p_value == pytest.approx(1.0)


def test_shapes_are_checked() -> None:
    with pytest.raises(ValueError, match="same"):
        stats.difference(base=np.ones((2, 3)), other=np.ones((2, 4)), paired=False)
    with pytest.raises(ValueError, match="same seeds"):
        stats.difference(base=np.ones((2, 3)), other=np.ones((3, 3)), paired=True)
    with pytest.raises(ValueError, match="level"):
        stats.interval_from_moments(stats.mean_moments([np.ones((2, 3))]), level=1.5)


# --------------------------------------------------------------------------- simulation
# A crossed seed x query world: query q has a difficulty p_q ~ U(mu - 0.35, mu + 0.35) shared by
# every seed and every row, seed s of a row shifts it by u_s ~ N(0, 0.02) (a seed std of 2 points
# of R@1), and each (seed, query) hit is Bernoulli(p_q + u_s). The truth a row's interval should
# cover is its expected R@1 over queries and seeds, mu.
QUERIES, SEED_STD = 300, 0.02


def _world(rng: np.random.Generator, *, reps: int, seeds: int, mu: float, difficulty: np.ndarray | None = None,
           effect: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    if difficulty is None:
        difficulty = mu + rng.uniform(-0.35, 0.35, (reps, 1, QUERIES))
    shift = rng.normal(0.0, SEED_STD, (reps, seeds, 1))
    p = np.clip(difficulty + effect + shift, 0.0, 1.0).astype(np.float32)
    return (rng.random((reps, seeds, QUERIES), dtype=np.float32) < p).astype(np.float32), difficulty


@pytest.mark.parametrize("seeds", [2, 3, 5])
def test_simulated_type_one_error_and_power(seeds: int) -> None:
    """Under a true null (two rows, same difficulty per query, independent seeds) the report's tests reject
    at alpha 0.05 at their nominal rate; 10,000 / 4,000 / 4,000 replicates (binomial SE 0.002-0.0035).

    Measured (these seeds), paired t / Welch-type t: type-I 0.038 / 0.034, 0.049 / 0.041, 0.047 / 0.046
    for 2 / 3 / 5 seeds per row (the Welch df is slightly conservative at 2 seeds with equal variances:
    tests/orchestrator/test_stats_difference.py); power against a 5-point R@1 gain, 300 queries: paired
    0.077 / 0.20 / 0.46, Welch 0.10 / 0.27 / 0.54. The pooled-df test these replace had 0.14 / 0.29 / 0.55 here
    but 0.058-0.074 type-I when the rows' seed variances differ. Power is low with 2-3 seeds because the seed
    std of 2 points alone gives the difference of two 2-seed means an SD of 2 points, plus the binomial noise.
    """
    reps = {2: 10_000, 3: 4_000, 5: 4_000}[seeds]  # 2 seeds sit nearest the window's edge: more replicates
    rng = np.random.default_rng(100 + seeds)
    base, difficulty = _world(rng, reps=reps, seeds=seeds, mu=0.45)
    same, _ = _world(rng, reps=reps, seeds=seeds, mu=0.45, difficulty=difficulty)
    better, _ = _world(rng, reps=reps, seeds=seeds, mu=0.45, difficulty=difficulty, effect=0.05)
    for paired in (True, False):
        def p_of(other: np.ndarray, paired: bool = paired) -> np.ndarray:
            m = stats.paired_moments(base=base, other=other) if paired else stats.mean_moments([base, other])
            return stats.difference_from_moments(m, paired=paired)[3]

        type_one, power = float(np.mean(p_of(same) < 0.05)), float(np.mean(p_of(better) < 0.05))
        print(f"seeds={seeds} paired={paired}: type-I {type_one:.4f}, power(5 points) {power:.3f}")
        assert (0.03 if seeds == 2 and not paired else 0.035) <= type_one <= 0.065
        floor = {True: {2: 0.06, 3: 0.15, 5: 0.4}, False: {2: 0.08, 3: 0.2, 5: 0.45}}[paired]
        assert power > floor[seeds]  # a floor under the measured value, not the claim


@pytest.mark.parametrize("seeds", [2, 3, 5])
def test_simulated_interval_coverage(seeds: int) -> None:
    """95% intervals of a row cover its true R@1 0.92-0.98 of the time; 2,000 replicates (SE 0.005).

    Measured (these seeds): 0.966 / 0.966 / 0.968 for 2 / 3 / 5 seeds. The two-stage bootstrap it
    replaces covered 0.74 with 3 seeds.
    """
    reps = 2_000
    rng = np.random.default_rng(200 + seeds)
    x, _ = _world(rng, reps=reps, seeds=seeds, mu=0.5)
    _, low, high = stats.interval_from_moments(stats.mean_moments([x]))
    coverage = float(np.mean((low <= 0.5) & (0.5 <= high)))
    print(f"seeds={seeds}: coverage {coverage:.4f}")
    assert 0.92 <= coverage <= 0.98
