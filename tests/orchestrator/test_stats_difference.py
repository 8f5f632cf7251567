"""Delta with its interval, the paired and the Welch-type test, and the power of a design (orchestrator/stats.py).

Simulation world (crossed seeds x queries, as in test_stats.py): query q has a difficulty d_q shared by every
seed and both rows; seed s of row a shifts it by u_as ~ N(0, sd_a), of row b by u_bs ~ N(0, sd_b), with
corr(u_as, u_bs) = rho; each (seed, query) hit is Bernoulli(clip(d_q + effect + u, 0, 1)), and the same
seed number couples the two rows query by query too (same initialisation and data order): with
probability rho a query's hit in row b uses the same uniform draw as in row a (common random numbers). The estimand is the expected metric over seeds
and query sets, so the true Delta is E[clip(d + effect + u_b)] - E[clip(d + u_a)], computed by quadrature
(near the ceiling the clip makes a row with a larger seed SD lower in expectation: the true Delta is not 0).
A test's type-I error is the rate at which its 95% interval misses the true Delta (the interval is the
inversion of the test; `test_p_value_and_interval_agree` pins that); coverage is one minus it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from orchestrator import stats

QUERIES = 300
REPS = 4000  # binomial SE of a rate near 0.05: 0.0034, the window 0.035-0.065 is +-4.4 SE
# (difficulty range, label): the middle of the scale, and near the ceiling (mean 0.95, as R@20)
LEVELS = {"middle": (0.10, 0.80), "ceiling": (0.90, 1.00)}
SDS = [(0.01, 0.04), (0.005, 0.06)]  # seed SDs of the two rows: 1 vs 4 and 0.5 vs 6 points


def _truth(*, lo: float, hi: float, sd: float, effect: float = 0.0) -> float:
    """E[clip(d + effect + u)] for d ~ U(lo, hi), u ~ N(0, sd), by midpoint quadrature."""
    d = lo + (hi - lo) * (np.arange(400) + 0.5) / 400
    u = sd * sps.norm.ppf((np.arange(400) + 0.5) / 400) if sd > 0 else np.zeros(1)
    return float(np.clip(d[:, None] + effect + u[None, :], 0, 1).mean())


def _world(rng: np.random.Generator, *, seeds: int, level: str, sd_a: float, sd_b: float, rho: float,
           effect: float = 0.0, reps: int = REPS) -> tuple[np.ndarray, np.ndarray, float]:
    """(base, other) samples (reps, seeds, queries) and the true Delta."""
    lo, hi = LEVELS[level]
    d = rng.uniform(lo, hi, (reps, 1, QUERIES))
    z1 = rng.normal(size=(reps, seeds, 1))
    z2 = rho * z1 + math.sqrt(1 - rho**2) * rng.normal(size=(reps, seeds, 1))
    pa = np.clip(d + sd_a * z1, 0, 1).astype(np.float32)
    pb = np.clip(d + effect + sd_b * z2, 0, 1).astype(np.float32)
    ua = rng.random((reps, seeds, QUERIES), dtype=np.float32)
    ub = np.where(rng.random(ua.shape) < rho, ua, rng.random(ua.shape, dtype=np.float32))
    a, b = (ua < pa).astype(np.float32), (ub < pb).astype(np.float32)
    truth = _truth(lo=lo, hi=hi, sd=sd_b, effect=effect) - _truth(lo=lo, hi=hi, sd=sd_a)
    return a, b, truth


def _moments(a: np.ndarray, b: np.ndarray, *, paired: bool) -> stats.Moments:
    return stats.paired_moments(base=a, other=b) if paired else stats.mean_moments([a, b])


def _miss(a: np.ndarray, b: np.ndarray, truth: float, *, paired: bool) -> float:
    _, low, high, _, _ = stats.difference_from_moments(_moments(a, b, paired=paired), paired=paired)
    return float(np.mean((truth < low) | (truth > high)))


@pytest.mark.parametrize("seeds", [2, 3, 5])
def test_type_one_error_with_unequal_seed_variances_and_correlated_seeds(seeds: int) -> None:
    """Seed SDs 1 vs 4 and 0.5 vs 6 points; the paired test at seed correlation 0 / 0.5 / 0.9 (same seed
    numbers), the Welch-type test with independent seeds (other seed numbers): type-I within 0.035-0.065.

    Measured with these seeds (4,000 replicates each) are printed; the pooled-df t test of the earlier
    report was 0.058-0.074 at 3-5 seeds in the 0.5 vs 6 case (anti-conservative)."""
    rng = np.random.default_rng(1000 * seeds)
    rates = {}
    for sd_a, sd_b in SDS:
        for rho in (0.0, 0.5, 0.9):
            a, b, truth = _world(rng, seeds=seeds, level="middle", sd_a=sd_a, sd_b=sd_b, rho=rho)
            rates[f"paired sd {sd_a * 100:g}/{sd_b * 100:g} rho {rho}"] = _miss(a, b, truth, paired=True)
            if rho == 0.0:
                rates[f"welch sd {sd_a * 100:g}/{sd_b * 100:g}"] = _miss(a, b, truth, paired=False)
    print(f"seeds={seeds}: " + ", ".join(f"{k} {v:.4f}" for k, v in rates.items()))
    assert all(0.035 <= v <= 0.065 for v in rates.values()), rates


@pytest.mark.parametrize("seeds", [2, 3, 5])
def test_type_one_error_near_the_ceiling(seeds: int) -> None:
    """Mean 0.95 (as R@20), seed SD 2 points in both rows, correlation 0 / 0.5 / 0.9: type-I 0.035-0.065.

    NOT held at 2 seeds with correlation 0.9 (0.070, see below). NOT held either: at the ceiling
    with seed SDs 1 vs 4 or 0.5 vs 6 points the clip makes one row's seed values skewed and the t tests run
    0.053-0.10 at 3-5 seeds; a seed SD of 6 points at 0.95 is a row that half its seeds saturate."""
    rng = np.random.default_rng(2000 + seeds)
    rates = {}
    for rho in (0.0, 0.5, 0.9):
        a, b, truth = _world(rng, seeds=seeds, level="ceiling", sd_a=0.02, sd_b=0.02, rho=rho)
        rates[f"paired rho {rho}"] = _miss(a, b, truth, paired=True)
        if rho == 0.0:
            rates["welch"] = _miss(a, b, truth, paired=False)
    print(f"seeds={seeds} ceiling: " + ", ".join(f"{k} {v:.4f}" for k, v in rates.items()))
    # NOT held: 2 seeds at correlation 0.9 near the ceiling, measured 0.070 (one df, differences that are
    # mostly 0 on saturated queries); pinned below 0.08 so that it cannot get worse unnoticed
    held = {k: v for k, v in rates.items() if not (seeds == 2 and k == "paired rho 0.9")}
    assert all(0.035 <= v <= 0.065 for v in held.values()), rates
    assert all(v < 0.08 for v in rates.values()), rates


def test_ceiling_with_unequal_seed_variances_is_measured() -> None:
    """The case the tests above do not hold, measured so a change shows (3 seeds, 4,000 replicates)."""
    rng = np.random.default_rng(3003)
    a, b, truth = _world(rng, seeds=3, level="ceiling", sd_a=0.005, sd_b=0.06, rho=0.0)
    paired, welch = _miss(a, b, truth, paired=True), _miss(a, b, truth, paired=False)
    print(f"ceiling 0.5 vs 6 points, 3 seeds: paired {paired:.4f}, welch {welch:.4f}")
    assert paired < 0.12 and welch < 0.12


@pytest.mark.parametrize("seeds", [2, 3, 5])
def test_welch_with_equal_seed_variances(seeds: int) -> None:
    """Equal seed SDs (2 points), independent seeds: the Welch-type df is exact for 3 and 5 seeds; with 2 seeds
    the df estimate from two one-df variances is noisy and the test is slightly conservative (measured 0.034,
    10,000 replicates; the plain Satterthwaite df gave 0.021), never anti-conservative."""
    reps = 10_000 if seeds == 2 else REPS
    rng = np.random.default_rng(77 + seeds)
    a, b, truth = _world(rng, seeds=seeds, level="middle", sd_a=0.02, sd_b=0.02, rho=0.0, reps=reps)
    rate = _miss(a, b, truth, paired=False)
    print(f"seeds={seeds}: welch type-I {rate:.4f}")
    assert (0.025 if seeds == 2 else 0.035) <= rate <= 0.065


@pytest.mark.parametrize("seeds", [2, 3, 5])
def test_delta_interval_covers_the_true_difference(seeds: int) -> None:
    """A real 5-point effect, seed SDs 1 vs 4 points: the Delta interval covers the true Delta 0.93-0.97 of
    the time, paired (rho 0.5) and Welch (independent seeds)."""
    rng = np.random.default_rng(300 + seeds)
    cover = {}
    for rho, paired in ((0.5, True), (0.0, False)):
        a, b, truth = _world(rng, seeds=seeds, level="middle", sd_a=0.01, sd_b=0.04, rho=rho, effect=0.05)
        assert truth == pytest.approx(0.05, abs=0.002)
        cover["paired" if paired else "welch"] = 1 - _miss(a, b, truth, paired=paired)
    print(f"seeds={seeds}: coverage {cover}")
    assert all(0.93 <= v <= 0.97 for v in cover.values()), cover


@pytest.mark.parametrize("seeds", [3, 5])
def test_paired_power_is_at_least_the_unpaired_one_at_correlated_seeds(seeds: int) -> None:
    """Seed SD 2 points in both rows, a 5-point effect, seed correlation 0.9: the paired test finds it at least
    as often as the Welch-type test on the same data (measured 0.65 vs 0.53 at 3 seeds, 0.99 vs 0.83 at 5).
    NOT held at 2 seeds (0.20 vs 0.22: one df) nor at correlation 0.5 in this world (measured
    paired 0.30 vs Welch 0.40 at 3 seeds, 0.69 vs 0.71 at 5): the paired df (k - 1 instead of ~2k - 2) costs
    more than a correlation of 0.5 gives, and the Welch test's query part, which assumes independent rows,
    shrinks when the rows are coupled query by query."""
    rng = np.random.default_rng(500 + seeds)
    for rho in (0.9,):
        a, b, _ = _world(rng, seeds=seeds, level="middle", sd_a=0.02, sd_b=0.02, rho=rho, effect=0.05)
        p_pair = stats.difference_from_moments(_moments(a, b, paired=True), paired=True)[3]
        p_welch = stats.difference_from_moments(_moments(a, b, paired=False), paired=False)[3]
        power_pair, power_welch = float(np.mean(p_pair < 0.05)), float(np.mean(p_welch < 0.05))
        print(f"seeds={seeds} rho={rho}: power paired {power_pair:.3f}, welch {power_welch:.3f}")
        assert power_pair >= power_welch


def test_p_value_and_interval_agree() -> None:
    """The interval is the inversion of the test: 0 lies outside it exactly when p < 0.05."""
    rng = np.random.default_rng(9)
    a, b, _ = _world(rng, seeds=3, level="middle", sd_a=0.02, sd_b=0.03, rho=0.5, effect=0.03, reps=500)
    for paired in (True, False):
        _, low, high, p, _ = stats.difference_from_moments(_moments(a, b, paired=paired), paired=paired)
        assert np.array_equal((low > 0) | (high < 0), p < 0.05)
        assert 0 < np.mean(p < 0.05) < 1  # both outcomes occur: the check is not vacuous


def test_difference_by_hand_paired_and_welch() -> None:
    """Per-seed values only (one query each, so no query part): the textbook paired and Welch t tests."""
    base = np.array([[0.40], [0.44], [0.47]])
    other = np.array([[0.46], [0.47], [0.55]])
    paired = stats.difference(base=base, other=other, paired=True)
    ref = sps.ttest_rel(other[:, 0], base[:, 0])
    assert paired.test == stats.PAIRED_T and paired.df == 2
    assert paired.delta == pytest.approx(0.0566667, abs=1e-6) and paired.p_value == pytest.approx(ref.pvalue)
    welch = stats.difference(base=base, other=other, paired=False)
    va, vb = base[:, 0].var(ddof=1) / 3, other[:, 0].var(ddof=1) / 3
    r = (va + vb) ** 2 / (va**2 + vb**2)
    assert welch.test == stats.WELCH_T and welch.df == pytest.approx(min(max(4 * r - 2, 2), 4))
    t = welch.delta / math.sqrt(va + vb)
    assert welch.p_value == pytest.approx(2 * sps.t.sf(t, welch.df))
    half = sps.t.ppf(0.975, welch.df) * math.sqrt(va + vb)
    assert (welch.low, welch.high) == pytest.approx((welch.delta - half, welch.delta + half))


def test_one_seed_gives_delta_only_and_a_query_level_mcnemar() -> None:
    a = np.array([[1, 0, 1, 1, 0, 0, 1, 0]], dtype=float)
    b = np.array([[1, 1, 1, 1, 1, 0, 1, 1]], dtype=float)
    d = stats.difference(base=a, other=b, paired=True)
    assert d.delta == pytest.approx(3 / 8) and math.isnan(d.p_value) and math.isnan(d.low) and d.test == ""
    assert stats.query_level_test(base=a, other=b) == pytest.approx(stats.mcnemar_exact(a=a[0], b=b[0]))
    assert stats.query_level_test(base=a[:, :4] * 0.5, other=b[:, :4]) is None  # not binary


def test_power_figures_of_issue_21() -> None:
    """The pooled seed SD of cpu-modules (4.81 points of R@1): MDE 14.8 / 9.7 / 6.4 points at 3 / 5 / 10 seeds,
    a 5-point effect needs 16 seeds per row (25 with Holm over 7 comparisons); power of the 3-seed design
    for gaps of 2.3 / 4.6 / 7.9 / 10.5 points 0.07 / 0.15 / 0.34 / 0.53 (the issue's independent figures)."""
    sd = 4.81
    assert [round(stats.minimal_detectable_effect(seed_sd=sd, seeds=k), 1) for k in (3, 5, 10)] == [14.8, 9.7, 6.4]
    assert stats.seeds_for_power(effect=5, seed_sd=sd) == 16
    assert stats.seeds_for_power(effect=5, seed_sd=sd, comparisons=7) == 25
    assert [round(stats.power(effect=e, seed_sd=sd, seeds=3), 2) for e in (2.3, 4.6, 7.9, 10.5)] == [
        0.07, 0.15, 0.34, 0.53]
    mde = stats.minimal_detectable_effect(seed_sd=sd, seeds=5, comparisons=7)
    assert stats.power(effect=mde, seed_sd=sd, seeds=5, comparisons=7) == pytest.approx(0.8, abs=1e-4)
    assert stats.seeds_for_power(effect=0.5, seed_sd=sd, most=50) is None


def test_power_matches_a_simulation_of_the_welch_test() -> None:
    """The noncentral-t power of the plan against the report's own test on simulated per-seed values."""
    rng = np.random.default_rng(4)
    k, sd, effect = 5, 0.03, 0.05
    a = rng.normal(0.5, sd, (20_000, k, 1))
    b = rng.normal(0.5 + effect, sd, (20_000, k, 1))
    p = stats.difference_from_moments(_moments(a, b, paired=False), paired=False)[3]
    assert float(np.mean(p < 0.05)) == pytest.approx(stats.power(effect=effect, seed_sd=sd, seeds=k), abs=0.02)


def test_pooled_seed_sd() -> None:
    sd, df = stats.pooled_seed_sd([[1.0, 3.0], [5.0, 5.0, 8.0], [7.0], [math.nan, 2.0]])
    assert df == 3 and sd == pytest.approx(math.sqrt((2.0 + 6.0) / 3))
    assert math.isnan(stats.pooled_seed_sd([[1.0]])[0])
