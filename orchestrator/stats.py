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
- Test of a row against the baseline: query difficulty cancels in the paired difference, so the
  seed part dominates. A t test on the difference with the seed variance POOLED over the two rows
  (df = k_a + k_b - 2) is exact for equal seed variances; Welch's df (between 1 and 2 for k = 2)
  gave a type-I error of 0.029 at k = 2, the pivot above with two independent chi-squares 0.004,
  and an exact permutation over seeds can never reach p < 0.05 with 2 seeds per row (6 distinct
  splits). The query part is added to the variance, the degrees of freedom stay those of the seeds
  (conservative when rows differ query by query beyond seed noise, which over-claims nothing).
- One seed per row: the seed variance cannot be estimated; the interval and test cover the query
  sample only (binary outcomes: McNemar's exact test), and `seed_variance` says so.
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


# --------------------------------------------------------------------------- paired test
@dataclass(frozen=True)
class Comparison:
    delta: float  # other's seed-mean minus the baseline's
    p_value: float  # two-sided
    test: str  # "seed-query-t" | "mcnemar" | "query-only"
    seed_variance: bool  # False when neither row has 2 seeds: the test covers the query sample only


def paired_test_from_moments(m: Moments) -> tuple[np.ndarray, np.ndarray]:
    """(delta, p), each (R,), for baseline row 0 vs row 1 with >= 2 seeds in at least one row."""
    base, other = m.seed_values
    ka, kb = base.shape[1], other.shape[1]
    df = ka + kb - 2
    if df < 1:
        raise ValueError("the seed-query t test needs 2 seeds in at least one row")
    delta = other.mean(axis=1) - base.mean(axis=1)
    sa = base.var(axis=1, ddof=1) * (ka - 1) if ka > 1 else 0.0
    sb = other.var(axis=1, ddof=1) * (kb - 1) if kb > 1 else 0.0
    pooled = (sa + sb) / df  # one seed variance for both rows: exact df for k = 2 (docstring)
    residual = _residual(m)
    shared = np.maximum(m.contrast_var - residual / ka - residual / kb, 0.0)
    var = pooled * (1 / ka + 1 / kb) + shared
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.abs(delta) / np.sqrt(var)
    p = np.where(var > 0, 2 * sps.t.sf(t, df), np.where(delta == 0, 1.0, 0.0))
    return delta, p


def paired_test(*, base: np.ndarray, other: np.ndarray, statistic: Statistic | None = None, n_boot: int = 1000,
                seed: int = 0) -> Comparison:
    """Two-sided test of `other` against `base`: samples (seeds, queries[, columns]) on the same queries.

    With one seed in both rows the seed variance is not estimable: binary per-query outcomes
    (statistic=None on 0/1 values) get McNemar's exact test on the two runs, anything else a normal
    test on the query-bootstrap variance; `seed_variance` is then False.
    """
    base, other = np.asarray(base), np.asarray(other)
    if statistic is None:
        if base.ndim != 2 or other.ndim != 2:
            raise ValueError(f"the mean statistic needs (seeds, queries) samples, got {base.shape=} {other.shape=}")
        if base.shape[0] == other.shape[0] == 1 and _binary(base) and _binary(other):
            p = mcnemar_exact(a=base[0], b=other[0])
            return Comparison(delta=float(other.mean() - base.mean()), p_value=p, test="mcnemar",
                              seed_variance=False)
        m = mean_moments([base, other])
    else:
        m = bootstrap_moments([base, other], statistic=statistic, n_boot=n_boot, seed=seed)
    if base.shape[0] == other.shape[0] == 1:
        delta = float(m.seed_values[1][0, 0] - m.seed_values[0][0, 0])
        sd = math.sqrt(float(m.contrast_var[0]))
        p = 2 * float(sps.norm.sf(abs(delta) / sd)) if sd > 0 else (1.0 if delta == 0 else 0.0)
        return Comparison(delta=delta, p_value=p, test="query-only", seed_variance=False)
    delta_arr, p_arr = paired_test_from_moments(m)
    return Comparison(delta=float(delta_arr[0]), p_value=float(p_arr[0]), test="seed-query-t", seed_variance=True)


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
