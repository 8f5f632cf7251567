"""Statistics for ablation tables as pure functions on arrays: seed aggregation, intervals over
seeds and queries, paired tests between rows, multiple-testing correction.

Why these: the paper's Tab. 4 gaps are single runs on 332 queries (one query = 0.3 points of
R@1), so a table needs to say how much of a gap is noise, and there are two sources of it: the
training seed (a seed-to-seed R@1 std of a few points is common) and the sample of test queries.

The data of one row is a (seeds, queries) array of per-query outcomes (a top-1 hit, or the columns
max F1 is computed from) on the SAME queries for every seed. The row's value is the mean over
seeds of the per-seed statistic. Its error has three parts (a crossed seed x query design):
  seed effect u_s (variance s_u^2 / k), query difficulty d_q shared by every seed and every row
  (s_d^2 / Q), and the per-(seed, query) residual (s_e^2 / (k Q)).
- The spread of the k per-seed values estimates s_u^2 + s_e^2 / Q, with only k - 1 degrees of
  freedom.
- Resampling the query indices jointly across the seeds (the same indices for every seed, and for
  every row in a comparison) gives the query part s_d^2 / Q + s_e^2 / (k Q); the per-seed query
  variances tell the residual apart (their mean minus the joint one is s_e^2 (k - 1) / (k Q)), so
  it is not counted twice. For a per-query mean (Recall@N) these moments have closed forms; for
  any other statistic (max F1) they come from a bootstrap over the shared query indices.

How seeds are handled is where the small-k cases decide (numbers: tests/orchestrator/test_stats.py,
simulation with a seed std of 2 points of R@1 and 300 queries of varying difficulty):
- The plain two-level bootstrap (resample the seeds, and the same query indices for all of them,
  percentile interval) counts each seed's binomial noise twice, once through the queries and again
  through the seeds, and has no notion of the t_{k-1} tail (2 seeds have 3 distinct resamples). In
  the simulation it covered 0.971 / 0.979 / 0.980 with 2 / 3 / 5 seeds (on the 0.98 edge), and its
  paired version rejected a true null 0.022 / 0.022 / 0.011 of the time (1,000 replicates each):
  calibrated by accident of two errors, and losing power. So the seed part is treated by its
  exact small-sample law, the scaled chi-square with k - 1 degrees of freedom, and the query part
  by the bootstrap moments with the residual counted once.
- Interval: a generalised pivotal quantity, value - Z sqrt(A (k-1) / W + B) with Z ~ N(0, 1),
  W ~ chi^2_{k-1}, A = seed spread / k, B = the query part without the residual. A Welch-
  Satterthwaite t interval covered 0.88 at k = 2 (one degree of freedom mixed with a precise part
  is what that approximation gets wrong); the pivot covers 0.955-0.975 for k = 2, 3, 5, seed std
  0 to 4 points, 100 or 300 queries.
- Difference of a row and the baseline (Delta, its interval and its test are one construction:
  the interval is the set of differences the test would not reject). Query difficulty cancels in
  the difference, so the seed part dominates. Two tests, the report names the one used per row:
  * seed-paired t (`paired-t`), when both rows ran the same seed numbers AND have the same
    trainable parameter shapes (then a seed fixes initialisation and data order in both rows, so
    their runs may be correlated seed by seed AND query by query): the per-seed differences are
    analysed as ONE row (`paired_moments`: their own query residual is subtracted, not two
    independent ones), t on their mean, df = k - 1. Exact for any pair of seed variances and any
    correlation under normal seed effects.
  * Welch-type t (`welch-t`) otherwise: the two seed variances are estimated apart, with
    Satterthwaite's degrees of freedom corrected for the bias of the plug-in (a squared sample
    variance over-estimates sigma^4 by (k + 1) / (k - 1)), nu = (k + 1) r - 2 for equal k with
    r = (A + B)^2 / (A^2 + B^2), clamped to [min k - 1, k_a + k_b - 2]. The plain plug-in df rejected a
    true null 0.021-0.033 of the time at 2 seeds (conservative); the pooled df (k_a + k_b - 2) of the
    earlier table 0.058-0.074 at 3-5 seeds for seed SDs 1 vs 4 and 0.5 vs 6 points (anti-
    conservative). It assumes independent rows: two rows coupled query by query (same seeds, other
    shapes) shrink its query part.
  The query part the seed spread does not hold (rows that differ query by query beyond the seed
  noise) is added to the variance UNclamped (an unbiased moment; a clamp at 0 biased the variance up
  and made the paired test reject 0.028 at 2 seeds), the total kept >= half the seed part; the
  degrees of freedom stay those of the seeds.
  Measured (tests/orchestrator/test_stats_difference.py, 4,000 replicates a case, 300 queries):
  type-I 0.036-0.056 for seed SDs 1 vs 4 and 0.5 vs 6 points at correlation 0 / 0.5 / 0.9 and 2 / 3 / 5
  seeds; Delta coverage 0.947-0.963; near the ceiling (mean 0.95) with seed SD 2 points 0.033-0.053,
  except 2 seeds at correlation 0.9 (0.070). NOT held: the ceiling with seed SDs 1 vs 4 or 0.5 vs 6
  (the clip skews one row's seed values: 0.053-0.10), and paired power >= Welch power only at
  correlation 0.9 with 3-5 seeds (at 0.5, and at 2 seeds, the k - 1 df cost more than pairing gives).
- One seed in a row: its seed variance cannot be estimated, so there is no test of the module
  effect, only Delta (`difference` says test "" and p NaN); with one seed in BOTH rows and binary
  outcomes a query-level McNemar p is available (`query_level_test`) and must be labelled so: it
  says the two runs differ on these queries, not that the module does (its type-I error as a test
  of the module is 0.107 at a seed SD of 2 points).
- Power (`power`, `minimal_detectable_effect`, `seeds_for_power`): the unpaired design with equal
  seed SDs (sigma, the spread of one seed's value, query noise included) in both rows, the
  noncentral t of the Welch statistic at df 2k - 2, two-sided, at alpha / m for m comparisons
  (Holm's first and strictest step, so the power of every comparison is at least this). Pairing
  can help when seeds correlate strongly (a correlation a plan does not know).
Holm's step-down correction keeps the family-wise error at alpha over all rows compared.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import special
from scipy import stats as sps

Statistic = Callable[[np.ndarray], float]  # per-query samples of one seed (axis 0 = queries) -> value


@dataclass(frozen=True)
class Summary:
    n: int
    mean: float
    std: float  # sample standard deviation (ddof=1); NaN for n < 2


def summarize(values: Sequence[float]) -> Summary:
    """n, mean and sample std of the finite values (NaNs, e.g. a metric a run did not log, are left out)."""
    arr = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if arr.size == 0:
        return Summary(n=0, mean=math.nan, std=math.nan)
    std = float(arr.std(ddof=1)) if arr.size > 1 else math.nan
    return Summary(n=int(arr.size), mean=float(arr.mean()), std=std)


# --------------------------------------------------------------------------- moments
@dataclass(frozen=True)
class Moments:
    """What the interval and the test need of one or two rows, batched over a leading axis R.

    For a comparison, row 0 is the baseline and row 1 the other row; `contrast_var` is then the
    query variance of (row 1 - row 0), both rows resampled with the same query indices.
    """

    seed_values: tuple[np.ndarray, ...]  # per row (R, k_i): the statistic of each seed
    query_var: tuple[np.ndarray, ...]  # per row (R,): variance of the seed-mean over query resamples
    seed_query_var: tuple[np.ndarray, ...]  # per row (R,): mean over seeds of one seed's query variance
    contrast_var: np.ndarray  # (R,): query variance of the last row minus the first (one row: its own)
    queries: int


def mean_moments(rows: Sequence[np.ndarray]) -> Moments:
    """Closed-form moments for the per-query MEAN (Recall@N): rows of shape (R, k_i, Q) or (k_i, Q)."""
    arrays = [np.asarray(r, dtype=np.float64) for r in rows]
    arrays = [a[None] if a.ndim == 2 else a for a in arrays]
    q = _check_queries(arrays, axis=2)
    seed_values = tuple(a.mean(axis=2) for a in arrays)
    query_means = [a.mean(axis=1) for a in arrays]  # (R, Q): per query, averaged over the row's seeds
    ddof = 1 if q > 1 else 0
    query_var = tuple(c.var(axis=1, ddof=ddof) / q for c in query_means)
    seed_query_var = tuple(a.var(axis=2, ddof=ddof).mean(axis=1) / q for a in arrays)
    contrast = query_means[-1] - query_means[0] if len(arrays) > 1 else query_means[0]
    return Moments(seed_values=seed_values, query_var=query_var, seed_query_var=seed_query_var,
                   contrast_var=contrast.var(axis=1, ddof=ddof) / q, queries=q)


def bootstrap_moments(rows: Sequence[np.ndarray], *, statistic: Statistic, n_boot: int = 1000,
                      seed: int = 0) -> Moments:
    """Moments of any per-seed statistic by a bootstrap over the shared query indices.

    Rows of shape (k_i, Q, ...) (no batch axis); every seed of every row is evaluated on the same
    resampled query indices in each draw, so query difficulty is shared as it is in the data.
    """
    arrays = [np.asarray(r) for r in rows]
    q = _check_queries(arrays, axis=1)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, q, size=(n_boot, q))
    seed_values, query_var, seed_query_var, row_draws = [], [], [], []
    for a in arrays:
        values = np.array([statistic(s) for s in a], dtype=np.float64)
        draws = np.array([[statistic(s[i]) for s in a] for i in idx], dtype=np.float64)  # (n_boot, k)
        seed_values.append(values[None])
        query_var.append(np.array([draws.mean(axis=1).var(ddof=1)]))
        seed_query_var.append(np.array([draws.var(axis=0, ddof=1).mean()]))
        row_draws.append(draws.mean(axis=1))
    contrast = row_draws[-1] - row_draws[0] if len(arrays) > 1 else row_draws[0]
    return Moments(seed_values=tuple(seed_values), query_var=tuple(query_var),
                   seed_query_var=tuple(seed_query_var), contrast_var=np.array([contrast.var(ddof=1)]), queries=q)


def _check_queries(arrays: Sequence[np.ndarray], *, axis: int) -> int:
    if not arrays or any(a.ndim <= axis for a in arrays):
        raise ValueError(f"rows need a seeds axis and a queries axis, got shapes {[a.shape for a in arrays]}")
    sizes = {a.shape[axis] for a in arrays}
    if len(sizes) != 1 or 0 in sizes or any(a.shape[axis - 1] == 0 for a in arrays):
        raise ValueError(f"rows need >= 1 seed and the same >= 1 queries, got shapes {[a.shape for a in arrays]}")
    return sizes.pop()


def _residual(m: Moments) -> np.ndarray:
    """(R,) per-seed residual variance of one seed's value, s_e^2 / Q, pooled over rows with >= 2 seeds.

    For a row with k seeds the mean per-seed query variance exceeds the joint one by
    s_e^2 / Q * (k - 1) / k. NaN where no row has 2 seeds (then it cannot be told apart).
    """
    parts, weights = [], []
    for values, joint, single in zip(m.seed_values, m.query_var, m.seed_query_var, strict=True):
        k = values.shape[1]
        if k > 1:
            parts.append((single - joint) * k)  # = (k - 1) * the row's estimate, weighted by its df
            weights.append(k - 1)
    if not parts:
        return np.full(m.contrast_var.shape, np.nan)
    return np.maximum(np.sum(parts, axis=0) / sum(weights), 0.0)


# --------------------------------------------------------------------------- interval
@dataclass(frozen=True)
class Interval:
    value: float  # mean over seeds of the per-seed statistic
    low: float
    high: float
    seeds: int
    seed_variance: bool  # False with one seed: the interval covers the query sample only


def interval_from_moments(m: Moments, *, level: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(value, low, high), each (R,), for one row's moments (see the module docstring)."""
    _check_level(level)
    values = m.seed_values[0]
    k = values.shape[1]
    centre = values.mean(axis=1)
    if k == 1:
        half = _z(level) * np.sqrt(m.query_var[0])
        return centre, centre - half, centre + half
    spread = values.var(axis=1, ddof=1) / k  # A: seed part, chi^2_{k-1} scaled
    residual = _residual(m) / k  # already inside the seed spread
    shared = np.maximum(m.query_var[0] - residual, 0.0)  # B: query difficulty, common to all seeds
    half = _pivot_half_width(spread=spread, shared=shared, df=k - 1, level=level)
    return centre, centre - half, centre + half


def seed_query_interval(*, samples: np.ndarray, statistic: Statistic | None = None, level: float = 0.95,
                        n_boot: int = 1000, seed: int = 0) -> Interval:
    """Interval of one row's seed-mean: samples (seeds, queries[, columns]) on the same queries.

    `statistic=None` means the per-query mean (Recall@N, closed form); any other statistic (max F1
    from (similarity, correct, has positive) columns) uses a bootstrap over the shared queries.
    """
    samples = np.asarray(samples)
    if statistic is None:
        if samples.ndim != 2:
            raise ValueError(f"the mean statistic needs (seeds, queries) samples, got {samples.shape=}")
        m = mean_moments([samples])
    else:
        m = bootstrap_moments([samples], statistic=statistic, n_boot=n_boot, seed=seed)
    value, low, high = (float(x[0]) for x in interval_from_moments(m, level=level))
    k = samples.shape[0]
    return Interval(value=value, low=low, high=high, seeds=k, seed_variance=k > 1)


@lru_cache(maxsize=16)
def _chi2_grid(df: int, n: int = 256) -> np.ndarray:
    """(k-1)/W at n mid-quantiles of W ~ chi^2_df: a deterministic quadrature of the pivot's law."""
    w = sps.chi2.ppf((np.arange(n) + 0.5) / n, df)
    return df / w


def _pivot_half_width(*, spread: np.ndarray, shared: np.ndarray, df: int, level: float,
                      iterations: int = 40) -> np.ndarray:
    """h with P(|Z| sqrt(spread (k-1)/W + shared) <= h) = level, by bisection (vectorised over R)."""
    scale = np.sqrt(spread[:, None] * _chi2_grid(df)[None, :] + shared[:, None])  # (R, n)
    z = _z(level)
    lo = np.zeros(spread.shape)
    hi = z * scale.max(axis=1) + 1e-300  # the heaviest grid point alone already covers `level`
    for _ in range(iterations):
        mid = (lo + hi) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            cover = np.where(scale > 0, special.erf(mid[:, None] / (scale * math.sqrt(2))), 1.0).mean(axis=1)
        below = cover < level
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return hi


# --------------------------------------------------------------------------- difference (Delta)
PAIRED_T = "paired-t"
WELCH_T = "welch-t"
MCNEMAR_QUERIES = "mcnemar (query-level)"
TESTS = {
    PAIRED_T: "seed-paired t on the per-seed differences (same seeds, same parameter shapes; df = seeds - 1)",
    WELCH_T: "Welch-type t (seed variances of the two rows apart; bias-corrected Satterthwaite df)",
    MCNEMAR_QUERIES: "McNemar's exact test on the two single runs: query-level, not a test of the module",
}


@dataclass(frozen=True)
class Difference:
    """Delta = other - base (seed means), its interval and two-sided p from one construction."""

    delta: float
    low: float  # NaN when no seed variance can be estimated (a row with one seed)
    high: float
    p_value: float  # NaN likewise
    test: str  # PAIRED_T | WELCH_T | "" (no test of the module effect)
    df: float  # NaN without a test


def welch_df(*, spread_a: np.ndarray, spread_b: np.ndarray, ka: int, kb: int) -> np.ndarray:
    """Satterthwaite's df with each squared variance term debiased (docstring), clamped to its range.

    spread_* = seed variance / k of each row (A, B). E[s^4] = sigma^4 (k + 1) / (k - 1), so sigma^4 / (k - 1)
    is estimated by s^4 / (k + 1), and the square of the sum loses its two variance terms' excess.
    """
    num = (spread_a + spread_b) ** 2 - 2 * spread_a**2 / (ka + 1) - 2 * spread_b**2 / (kb + 1)
    den = spread_a**2 / (ka + 1) + spread_b**2 / (kb + 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        nu = np.where(den > 0, num / den, float(ka + kb - 2))
    return np.clip(nu, min(ka, kb) - 1, ka + kb - 2)


def difference_from_moments(m: Moments, *, paired: bool, level: float = 0.95
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(delta, low, high, p, df), each (R,).

    `paired`: `m` holds ONE row, the per-seed differences other - base of seeds with the same numbers
    (`paired_moments`): a t on their mean, df = k - 1. Else `m` holds two rows, baseline first, each with
    >= 2 seeds: the Welch-type t (module docstring). Either way the query part the seed spread does not hold
    (rows that differ query by query beyond the seed noise) is added to the variance, UNclamped: the moment
    estimate is unbiased, and clamping a noisy estimate at 0 biased the variance up (type-I 0.028 instead of
    0.05 for the paired test at 2 seeds); only the total is kept at or above half the seed part.
    """
    _check_level(level)
    residual = _residual(m)
    if paired:
        if len(m.seed_values) != 1:
            raise ValueError("a paired test takes the moments of the per-seed differences (one row)")
        d = m.seed_values[0]
        k = d.shape[1]
        if k < 2:
            raise ValueError(f"a paired test needs 2 seeds, got {k}")
        delta = d.mean(axis=1)
        seed_part = d.var(axis=1, ddof=1) / k
        shared = m.query_var[0] - residual / k
        df = np.full(delta.shape, float(k - 1))
    else:
        base, other = m.seed_values
        ka, kb = base.shape[1], other.shape[1]
        if ka < 2 or kb < 2:
            raise ValueError(f"a test of the difference needs 2 seeds in both rows, got {ka} and {kb}")
        delta = other.mean(axis=1) - base.mean(axis=1)
        shared = m.contrast_var - residual / ka - residual / kb
        spread_a, spread_b = base.var(axis=1, ddof=1) / ka, other.var(axis=1, ddof=1) / kb
        seed_part = spread_a + spread_b
        df = welch_df(spread_a=spread_a, spread_b=spread_b, ka=ka, kb=kb)
    sd = np.sqrt(np.maximum(seed_part + shared, seed_part / 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.abs(delta) / sd
        p = np.where(sd > 0, 2 * sps.t.sf(t, df), np.where(delta == 0, 1.0, 0.0))
    half = sps.t.ppf((1 + level) / 2, df) * sd
    return delta, delta - half, delta + half, p, df


def paired_moments(*, base: np.ndarray, other: np.ndarray, statistic: Statistic | None = None,
                   n_boot: int = 1000, seed: int = 0) -> Moments:
    """Moments of the per-seed differences other - base (seeds in the same order, same seed numbers) as one
    row: (R, k, Q) / (k, Q) for the mean, (k, Q, ...) with a bootstrap over the shared queries otherwise.

    A seed's two runs may be correlated query by query (same initialisation and data order), so the
    differences are analysed as one row: their own residual, not two independent ones, is subtracted."""
    base, other = np.asarray(base), np.asarray(other)
    if base.shape != other.shape:
        raise ValueError(f"paired rows need the same seeds and queries, got {base.shape=} {other.shape=}")
    if statistic is None:
        return mean_moments([np.asarray(other, dtype=np.float64) - np.asarray(base, dtype=np.float64)])
    q = _check_queries([base], axis=1)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, q, size=(n_boot, q))
    values = np.array([statistic(b) - statistic(a) for a, b in zip(base, other, strict=True)], dtype=np.float64)
    draws = np.array([[statistic(b[i]) - statistic(a[i]) for a, b in zip(base, other, strict=True)] for i in idx],
                     dtype=np.float64)
    joint = np.array([draws.mean(axis=1).var(ddof=1)])
    return Moments(seed_values=(values[None],), query_var=(joint,),
                   seed_query_var=(np.array([draws.var(axis=0, ddof=1).mean()]),), contrast_var=joint, queries=q)


def difference(*, base: np.ndarray, other: np.ndarray, paired: bool, statistic: Statistic | None = None,
               level: float = 0.95, n_boot: int = 1000, seed: int = 0) -> Difference:
    """Delta of `other` against `base` (samples (seeds, queries[, columns]) on the same queries), its
    interval and test; a row with one seed gets Delta only (no interval, no p: module docstring)."""
    base, other = np.asarray(base), np.asarray(other)
    if statistic is None and (base.ndim != 2 or other.ndim != 2):
        raise ValueError(f"the mean statistic needs (seeds, queries) samples, got {base.shape=} {other.shape=}")
    if base.shape[0] < 2 or other.shape[0] < 2:
        _check_queries([base, other], axis=1)
        value = (lambda x: float(np.mean(x))) if statistic is None else statistic
        delta = float(np.mean([value(s) for s in other]) - np.mean([value(s) for s in base]))
        return Difference(delta=delta, low=math.nan, high=math.nan, p_value=math.nan, test="", df=math.nan)
    if paired:
        m = paired_moments(base=base, other=other, statistic=statistic, n_boot=n_boot, seed=seed)
    elif statistic is None:
        m = mean_moments([base, other])
    else:
        m = bootstrap_moments([base, other], statistic=statistic, n_boot=n_boot, seed=seed)
    d, low, high, p, df = (float(x[0]) for x in difference_from_moments(m, paired=paired, level=level))
    return Difference(delta=d, low=low, high=high, p_value=p, test=PAIRED_T if paired else WELCH_T, df=df)


def query_level_test(*, base: np.ndarray, other: np.ndarray) -> float | None:
    """McNemar's exact p of two single runs' binary per-query outcomes (1-D or (1, Q)); None otherwise.

    A query-level statement (these two runs differ on these queries), never a test of the module."""
    a, b = np.asarray(base), np.asarray(other)
    a, b = (x[0] if x.ndim == 2 and x.shape[0] == 1 else x for x in (a, b))
    if a.ndim != 1 or b.ndim != 1 or not (_binary(a) and _binary(b)):
        return None
    return mcnemar_exact(a=a, b=b)


# --------------------------------------------------------------------------- power of a design
def power(*, effect: float, seed_sd: float, seeds: int, comparisons: int = 1, alpha: float = 0.05) -> float:
    """Power of the unpaired two-row test at `seeds` per row for a true difference `effect` (same unit as
    seed_sd, the SD of one seed's value), two-sided at alpha / comparisons (Holm's strictest step)."""
    if seeds < 2:
        return math.nan
    if seed_sd <= 0:
        return 1.0 if effect != 0 else alpha / max(1, comparisons)
    df = 2 * seeds - 2
    a = alpha / max(1, comparisons)
    crit = sps.t.ppf(1 - a / 2, df)
    nc = abs(effect) / (seed_sd * math.sqrt(2 / seeds))
    upper = float(sps.nct.sf(crit, df, nc))
    if not 0.0 <= upper <= 1.0:  # scipy's noncentral t loses precision far out in the tail (large nc)
        upper = float(sps.norm.sf(crit - nc))
    return min(1.0, upper + float(sps.nct.cdf(-crit, df, nc)))


def minimal_detectable_effect(*, seed_sd: float, seeds: int, comparisons: int = 1, alpha: float = 0.05,
                              target: float = 0.8) -> float:
    """The smallest true difference the design finds with probability `target` (NaN below 2 seeds)."""
    if seeds < 2:
        return math.nan
    if seed_sd <= 0:
        return 0.0
    from scipy.optimize import brentq

    hi = seed_sd
    while power(effect=hi, seed_sd=seed_sd, seeds=seeds, comparisons=comparisons, alpha=alpha) < target:
        hi *= 2
    return float(brentq(lambda e: power(effect=e, seed_sd=seed_sd, seeds=seeds, comparisons=comparisons,
                                        alpha=alpha) - target, 0.0, hi, xtol=1e-6 * seed_sd))


def seeds_for_power(*, effect: float, seed_sd: float, comparisons: int = 1, alpha: float = 0.05,
                    target: float = 0.8, most: int = 500) -> int | None:
    """Seeds per row for power `target` at `effect`; None when even `most` seeds do not reach it."""
    for k in range(2, most + 1):  # power grows with the seeds: the first count that reaches the target
        if power(effect=effect, seed_sd=seed_sd, seeds=k, comparisons=comparisons, alpha=alpha) >= target:
            return k
    return None


def pooled_seed_sd(groups: Sequence[Sequence[float]]) -> tuple[float, int]:
    """(pooled within-group SD, its degrees of freedom) of per-seed values grouped by row (rows with
    one finite value add nothing); (NaN, 0) when no row has two."""
    ss, df = 0.0, 0
    for g in groups:
        x = np.asarray([v for v in g if v is not None and math.isfinite(v)], dtype=np.float64)
        if x.size > 1:
            ss += float(((x - x.mean()) ** 2).sum())
            df += x.size - 1
    return (math.sqrt(ss / df), df) if df else (math.nan, 0)


def _binary(a: np.ndarray) -> bool:
    return bool(np.all((a == 0) | (a == 1)))


def mcnemar_exact(*, a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided exact McNemar p-value for paired binary outcomes (e.g. top-1 hits of two rows).

    Only discordant pairs count: under H0 each is a fair coin, so p = binomial test of
    n01 successes in n01 + n10 trials at 0.5. No discordant pair -> p = 1.
    """
    a, b = _paired_bool(a, b)
    n01 = int(np.count_nonzero(~a & b))
    n10 = int(np.count_nonzero(a & ~b))
    if n01 + n10 == 0:
        return 1.0
    return float(sps.binomtest(n01, n01 + n10, 0.5, alternative="two-sided").pvalue)


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (same order as given; NaN stays NaN and is not counted)."""
    p = np.asarray(pvalues, dtype=np.float64)
    valid = np.flatnonzero(np.isfinite(p))
    out = np.full(p.shape, np.nan)
    m = valid.size
    order = valid[np.argsort(p[valid], kind="stable")]
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))  # monotone step-down
        out[i] = running
    return out.tolist()


def _paired_bool(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a).astype(bool)
    b = np.asarray(b).astype(bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired outcomes need equal 1-D shapes, got {a.shape=} {b.shape=}")
    return a, b


def _check_level(level: float) -> None:
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level=}")


def _z(level: float) -> float:
    return float(sps.norm.ppf((1 + level) / 2))
