"""Statistics for ablation tables as pure functions on arrays: seed aggregation, bootstrap
intervals, paired tests between rows, multiple-testing correction.

Why these: the paper's Tab. 4 gaps are single runs on 332 queries (one query = 0.3 points of
R@1), so a table needs to say how much of a gap is noise. Per-query top-1 outcomes of two rows
on the same queries are paired data: McNemar's exact test (one seed per row) or a paired
bootstrap over queries (seed-averaged outcomes, several seeds) uses that pairing; Holm's
step-down correction keeps the family-wise error at alpha over all rows compared to the baseline.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

Statistic = Callable[[np.ndarray], float]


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


def bootstrap_interval(
    *,
    samples: Sequence[np.ndarray],
    statistic: Statistic = lambda x: float(np.mean(x)),
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the seed-mean of `statistic` over per-query samples.

    `samples` holds one array of per-query values per seed (axis 0 = queries; further axes are
    carried along, e.g. (rank, similarity) pairs for max F1). With one seed the queries are
    resampled; with several, seeds are resampled first and then queries within each drawn seed
    (two-stage bootstrap), so the interval reflects both training noise and the query sample.
    """
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level=}")
    arrays = [np.asarray(s) for s in samples if len(s)]
    if not arrays:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    k = len(arrays)
    out = np.empty(n_boot, dtype=np.float64)
    for b in range(n_boot):
        picks = rng.integers(0, k, size=k) if k > 1 else (0,)
        vals = []
        for s in picks:
            arr = arrays[s]
            vals.append(statistic(arr[rng.integers(0, len(arr), size=len(arr))]))
        out[b] = float(np.mean(vals))
    alpha = (1 - level) / 2
    lo, hi = np.quantile(out, [alpha, 1 - alpha])
    return float(lo), float(hi)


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


def paired_bootstrap_p(*, a: np.ndarray, b: np.ndarray, n_boot: int = 10000, seed: int = 0) -> float:
    """Two-sided paired bootstrap p-value for mean(b - a) = 0 over queries.

    `a`, `b`: per-query outcomes on the same queries (e.g. top-1 hit rate averaged over seeds).
    The differences are centred (H0 imposed) and resampled; p = share of resampled |mean|
    at least the observed |mean| (with the +1 correction so p is never exactly 0).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired outcomes need equal 1-D shapes, got {a.shape=} {b.shape=}")
    d = b - a
    if d.size == 0:
        return math.nan
    observed = abs(float(d.mean()))
    if np.all(d == d[0]):
        return 1.0 if observed == 0 else 0.0
    rng = np.random.default_rng(seed)
    centred = d - d.mean()
    idx = rng.integers(0, d.size, size=(n_boot, d.size))
    means = np.abs(centred[idx].mean(axis=1))
    return float((1 + np.count_nonzero(means >= observed - 1e-12)) / (n_boot + 1))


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
