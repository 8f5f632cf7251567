"""orchestrator.stats against hand computations and scipy."""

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


def test_paired_bootstrap_detects_a_real_difference_and_not_noise() -> None:
    rng = np.random.default_rng(1)
    a = (rng.random(400) < 0.5).astype(float)
    better = np.where(rng.random(400) < 0.3, 1.0, a)  # b fixes 30% of the queries, breaks none
    assert stats.paired_bootstrap_p(a=a, b=better, n_boot=2000) < 0.01
    noise = np.where(rng.random(400) < 0.05, 1 - a, a)  # flips 5% in both directions
    assert stats.paired_bootstrap_p(a=a, b=noise, n_boot=2000) > 0.05
    assert stats.paired_bootstrap_p(a=a, b=a.copy()) == 1.0


def test_bootstrap_interval_covers_the_mean_and_narrows_with_more_queries() -> None:
    rng = np.random.default_rng(0)
    small = (rng.random(50) < 0.6).astype(float)
    big = (rng.random(2000) < 0.6).astype(float)
    lo_s, hi_s = stats.bootstrap_interval(samples=[small], n_boot=1000)
    lo_b, hi_b = stats.bootstrap_interval(samples=[big], n_boot=1000)
    assert lo_s <= small.mean() <= hi_s and lo_b <= big.mean() <= hi_b
    assert hi_b - lo_b < (hi_s - lo_s) / 3
    # the normal approximation of a proportion's interval is close for 2000 queries
    se = math.sqrt(big.mean() * (1 - big.mean()) / big.size)
    assert hi_b - lo_b == pytest.approx(2 * 1.96 * se, rel=0.15)


def test_bootstrap_over_seeds_widens_when_seeds_disagree() -> None:
    rng = np.random.default_rng(0)
    same = [(rng.random(300) < 0.6).astype(float) for _ in range(3)]
    spread = [(rng.random(300) < p).astype(float) for p in (0.4, 0.6, 0.8)]
    w_same = np.diff(stats.bootstrap_interval(samples=same, n_boot=1000))[0]
    w_spread = np.diff(stats.bootstrap_interval(samples=spread, n_boot=1000))[0]
    assert w_spread > 2 * w_same


def test_bootstrap_is_reproducible_with_its_seed() -> None:
    x = np.arange(20, dtype=float)
    assert stats.bootstrap_interval(samples=[x], seed=3) == stats.bootstrap_interval(samples=[x], seed=3)
