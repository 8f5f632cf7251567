"""The evaluation protocol (DATA_AND_PROTOCOL.md section 3) as pure functions on arrays.

Query = image descriptor, database = point-cloud descriptor ("2D->3D", the reported direction);
the reverse direction ("3D->2D") is the same computation with the roles swapped. Descriptors are
L2-normalised, so the dot product is the cosine similarity. Ranking is by similarity, ties broken
by the lower database index. A database item is a positive of a query when their planar distance
is <= the radius (inclusive).

Nothing here knows about torch models, files or MLflow: the training loop computes descriptors
and hands arrays in; the results are plain numbers and per-query arrays.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

NoPositivePolicy = Literal["exclude", "fail"]

# Elements of the (queries x database) similarity block held at once: 2**24 float32 = 64 MiB.
# Big enough that the matrix product runs at full speed, small enough for a 1M-item database
# (16 queries per block) on a laptop.
DEFAULT_BLOCK_ELEMENTS = 1 << 24


@dataclass(frozen=True)
class Retrieval:
    """What retrieval found for each query (Q queries, top-k kept)."""

    top_indices: np.ndarray  # (Q, k) int64 database indices, best first (ties: lower index first)
    top_similarities: np.ndarray  # (Q, k) float32
    first_positive_rank: np.ndarray  # (Q,) int64, 1-based rank of the best-ranked positive; 0 = no positive
    num_positives: np.ndarray  # (Q,) int64


@dataclass(frozen=True)
class QueryRecords:
    """Per-query results: what the statistics across ablation rows (bootstrap, paired tests) need."""

    query_index: np.ndarray  # (Q,) int64, the query's index in its split
    first_positive_rank: np.ndarray  # (Q,) int64, 1-based; 0 when the database holds no positive
    top1_index: np.ndarray  # (Q,) int64
    top1_similarity: np.ndarray  # (Q,) float32
    top1_distance: np.ndarray  # (Q,) float64, planar metres from the query to its top-1
    has_positive: np.ndarray  # (Q,) bool

    def to_csv(self) -> str:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(["query", "first_positive_rank", "top1_index", "top1_similarity", "top1_distance",
                         "has_positive"])
        for row in zip(self.query_index, self.first_positive_rank, self.top1_index, self.top1_similarity,
                       self.top1_distance, self.has_positive, strict=True):
            q, rank, idx, sim, dist, pos = row
            writer.writerow([int(q), int(rank), int(idx), repr(float(sim)), f"{float(dist):.3f}", int(bool(pos))])
        return buf.getvalue()


@dataclass(frozen=True)
class PRCurve:
    precision: np.ndarray  # (T + 1,) first point is (recall 0, precision 1), as scikit-learn does
    recall: np.ndarray  # (T + 1,)
    thresholds: np.ndarray  # (T,) distinct top-1 similarities, descending
    f1: np.ndarray  # (T,) F1 at each threshold


@dataclass(frozen=True)
class DirectionResult:
    metrics: dict[str, float]
    records: QueryRecords
    pr: PRCurve


def positive_sets(*, query_positions: np.ndarray, database_positions: np.ndarray, radius: float) -> list[np.ndarray]:
    """For each query, the sorted database indices within `radius` metres (planar, inclusive)."""
    if radius <= 0:
        raise ValueError(f"radius must be > 0, got {radius=}")
    q = np.asarray(query_positions, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(database_positions, dtype=np.float64).reshape(-1, 2)
    if len(d) == 0:
        return [np.zeros(0, dtype=np.int64) for _ in range(len(q))]
    tree = cKDTree(d)
    # The tree prunes with a tolerance; the exact inclusive test below decides (a candidate set
    # from a slightly larger ball, then the protocol's own comparison).
    candidates = tree.query_ball_point(q, r=radius * (1 + 1e-9) + 1e-9)
    out = []
    for i, cand in enumerate(candidates):
        idx = np.asarray(sorted(cand), dtype=np.int64)
        if len(idx):
            dist = np.hypot(d[idx, 0] - q[i, 0], d[idx, 1] - q[i, 1])
            idx = idx[dist <= radius]
        out.append(idx)
    return out


def retrieve(
    *,
    queries: np.ndarray,
    database: np.ndarray,
    positives: Sequence[np.ndarray],
    k: int,
    block_elements: int = DEFAULT_BLOCK_ELEMENTS,
) -> Retrieval:
    """Rank the database for each query by dot product; keep the top k and the first positive's rank.

    Works block by block over the queries so that a 1,000,000 x 256 database needs only the database
    itself plus one (block x database) similarity matrix. The rank of the first positive is exact
    (counted on the same similarity values that rank the top k, so ties are handled consistently).
    """
    q = np.ascontiguousarray(queries, dtype=np.float32)
    db = np.ascontiguousarray(database, dtype=np.float32)
    if q.ndim != 2 or db.ndim != 2 or q.shape[1] != db.shape[1]:
        raise ValueError(f"descriptor shapes must be (Q, D) and (N, D), got {q.shape=} {db.shape=}")
    if len(positives) != len(q):
        raise ValueError(f"need one positive set per query, got {len(positives)=} for {len(q)} queries")
    n_q, n_db = len(q), len(db)
    if n_db == 0:
        raise ValueError("the database is empty")
    k = min(k, n_db)
    top_idx = np.zeros((n_q, k), dtype=np.int64)
    top_sim = np.zeros((n_q, k), dtype=np.float32)
    first_rank = np.zeros(n_q, dtype=np.int64)
    num_pos = np.array([len(p) for p in positives], dtype=np.int64)
    step = max(1, block_elements // n_db)
    for start in range(0, n_q, step):
        stop = min(n_q, start + step)
        sims = q[start:stop] @ db.T  # (b, N)
        idx, val = _top_k_stable(sims, k=k)
        top_idx[start:stop], top_sim[start:stop] = idx, val
        beyond = []  # rows whose best-ranked positive is not among the top k
        for r in range(stop - start):
            pos = positives[start + r]
            if len(pos) == 0:
                continue
            hit = np.flatnonzero(np.isin(idx[r], pos))
            if len(hit):
                first_rank[start + r] = hit[0] + 1  # the top-k order is exact, ties included
            else:
                beyond.append(r)
        if beyond:
            p_idx = np.empty(len(beyond), dtype=np.int64)
            for j, r in enumerate(beyond):
                pos = positives[start + r]
                p_idx[j] = pos[int(np.argmax(sims[r, pos]))]  # first maximum = lowest index among tied positives
            block = sims[beyond]
            p_sim = block[np.arange(len(beyond)), p_idx][:, None]
            # Everything ranked before the best positive: strictly more similar, or equally similar
            # with a lower index (the stable tie-break).
            before = np.count_nonzero(block > p_sim, axis=1)
            before += np.count_nonzero((block == p_sim) & (np.arange(n_db)[None, :] < p_idx[:, None]), axis=1)
            first_rank[start + np.asarray(beyond)] = before + 1
    return Retrieval(top_indices=top_idx, top_similarities=top_sim, first_positive_rank=first_rank,
                     num_positives=num_pos)


# Columns per row sampled to bound the k-th largest similarity from below (see _top_k_stable).
_SAMPLE_PER_K = 32


def _top_k_stable(sims: np.ndarray, *, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Top k per row, best first; equal similarities ordered by lower column index.

    A full sort or partition of every row costs more than the matrix product that made it. The
    k-th largest of a strided sample of the row is a lower bound of the row's k-th largest, so
    every member of the true top k is >= it: one comparison pass yields a small candidate set
    (about _SAMPLE_PER_K * k per row, all of them when the row is one big tie) that is then sorted
    exactly by (-similarity, index).
    """
    b, n = sims.shape
    stride = n // (_SAMPLE_PER_K * k)
    if stride < 2:  # small database: sort whole rows
        order = np.lexsort((np.broadcast_to(np.arange(n), (b, n)), -sims), axis=-1)[:, :k]
        return order.astype(np.int64), np.take_along_axis(sims, order, axis=1)
    sample = sims[:, ::stride]
    m = sample.shape[1]
    bound = np.partition(sample, m - k, axis=1)[:, m - k]  # (b,) k-th largest of the sample
    rows, cols = np.nonzero(sims >= bound[:, None])  # row-major: rows ascending
    vals = sims[rows, cols]
    order = np.lexsort((cols, -vals, rows))
    rows, cols, vals = rows[order], cols[order], vals[order]
    counts = np.bincount(rows, minlength=b)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    if np.any(counts < k):  # only NaN similarities can leave a row short of k candidates
        raise ValueError("similarities contain NaN (descriptors must be finite)")
    take = starts[:, None] + np.arange(k)[None, :]  # (b, k) positions of each row's first k
    return cols[take].astype(np.int64), vals[take]


def recall_at(
    *, first_positive_rank: np.ndarray, ns: Sequence[int], no_positive: NoPositivePolicy = "exclude"
) -> dict[int, float]:
    """Recall@N: share of queries whose first positive ranks <= N.

    Queries without any positive (rank 0) are left out of the denominator ("exclude") or count as
    misses ("fail", the released code's behaviour). NaN when no query is left to count.
    """
    ranks = np.asarray(first_positive_rank)
    has = ranks > 0
    denom = int(has.sum()) if no_positive == "exclude" else len(ranks)
    out = {}
    for n in ns:
        hits = int(np.count_nonzero(has & (ranks <= n)))
        out[int(n)] = hits / denom if denom else float("nan")
    return out


def pr_curve(*, top1_similarity: np.ndarray, top1_is_positive: np.ndarray, has_positive: np.ndarray) -> PRCurve:
    """Precision/recall of top-1 acceptance over thresholds = every distinct top-1 similarity.

    Accept a query when its top-1 similarity >= threshold. TP: accepted and top-1 is a positive;
    FP: accepted and it is not; FN: rejected and the query has a positive in the database; TN:
    rejected and it has none. P = TP/(TP+FP), R = TP/(TP+FN).
    """
    sim = np.asarray(top1_similarity, dtype=np.float64)
    correct = np.asarray(top1_is_positive, dtype=bool)
    has = np.asarray(has_positive, dtype=bool)
    if np.any(correct & ~has):
        raise ValueError("a query's top-1 cannot be a positive when it has no positive")
    if len(sim) == 0:
        empty = np.zeros(0)
        return PRCurve(precision=np.ones(1), recall=np.zeros(1), thresholds=empty, f1=empty)
    order = np.argsort(-sim, kind="stable")
    s, c, h = sim[order], correct[order], has[order]
    tp = np.cumsum(c)
    fp = np.cumsum(~c)
    # FN at threshold t: rejected queries (after position i) that have a positive.
    fn = int(h.sum()) - np.cumsum(h)
    # The last position of each run of equal similarities is where that threshold's counts are complete.
    last = np.flatnonzero(np.r_[s[1:] != s[:-1], True])
    tp, fp, fn = tp[last], fp[last], fn[last]
    precision = tp / np.maximum(tp + fp, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = np.where(tp + fn > 0, tp / np.maximum(tp + fn, 1), 0.0)
        f1 = np.where(precision + recall > 0, 2 * precision * recall / (precision + recall), 0.0)
    return PRCurve(precision=np.r_[1.0, precision], recall=np.r_[0.0, recall], thresholds=s[last], f1=f1)


def max_f1(curve: PRCurve) -> tuple[float, float]:
    """(max F1, the threshold reaching it; the highest such threshold when several tie)."""
    if len(curve.f1) == 0:
        return 0.0, float("nan")
    i = int(np.argmax(curve.f1))
    return float(curve.f1[i]), float(curve.thresholds[i])


def average_precision(curve: PRCurve) -> float:
    """Step-wise area under the PR curve, sum (R_n - R_{n-1}) P_n (scikit-learn's definition).

    R is non-decreasing as the threshold falls (accepting a query never lowers TP, never raises FN).
    """
    return float(np.sum(np.diff(curve.recall) * curve.precision[1:]))


def evaluate_direction(
    *,
    query_descriptors: np.ndarray,
    query_positions: np.ndarray,
    database_descriptors: np.ndarray,
    database_positions: np.ndarray,
    radius: float = 20.0,
    recall_ns: Sequence[int] = (1, 5, 10, 15, 20),
    no_positive: NoPositivePolicy = "exclude",
    block_elements: int = DEFAULT_BLOCK_ELEMENTS,
    query_index: np.ndarray | None = None,
) -> DirectionResult:
    """The whole protocol for one direction: recall@N, max F1 (+ threshold), AP, per-query records.

    Metric keys: "recall@N", "max_f1", "max_f1_threshold", "ap", "queries", "no_positive_queries".
    """
    if no_positive not in ("exclude", "fail"):
        raise ValueError(f"no_positive must be 'exclude' or 'fail', got {no_positive=}")
    qpos = np.asarray(query_positions, dtype=np.float64).reshape(-1, 2)
    dpos = np.asarray(database_positions, dtype=np.float64).reshape(-1, 2)
    positives = positive_sets(query_positions=qpos, database_positions=dpos, radius=radius)
    k = max(recall_ns) if len(recall_ns) else 1
    ret = retrieve(queries=query_descriptors, database=database_descriptors, positives=positives, k=k,
                   block_elements=block_elements)
    ranks = ret.first_positive_rank
    has = ranks > 0
    top1 = ret.top_indices[:, 0]
    top1_sim = ret.top_similarities[:, 0]
    top1_dist = np.hypot(*(dpos[top1] - qpos).T) if len(qpos) else np.zeros(0)
    curve = pr_curve(top1_similarity=top1_sim, top1_is_positive=ranks == 1, has_positive=has)
    f1, thr = max_f1(curve)
    metrics: dict[str, float] = {f"recall@{n}": v for n, v in
                                 recall_at(first_positive_rank=ranks, ns=recall_ns, no_positive=no_positive).items()}
    metrics.update(max_f1=f1, max_f1_threshold=thr, ap=average_precision(curve), queries=float(len(ranks)),
                   no_positive_queries=float(np.count_nonzero(~has)))
    records = QueryRecords(
        query_index=np.arange(len(ranks)) if query_index is None else np.asarray(query_index, dtype=np.int64),
        first_positive_rank=ranks, top1_index=top1, top1_similarity=top1_sim, top1_distance=top1_dist,
        has_positive=has,
    )
    return DirectionResult(metrics=metrics, records=records, pr=curve)


@dataclass(frozen=True)
class EvalResult:
    """Both directions of one split. `metrics` keys: 2D->3D unprefixed, 3D->2D under "3d2d/"."""

    image_to_points: DirectionResult
    points_to_image: DirectionResult

    @property
    def metrics(self) -> dict[str, float]:
        out = dict(self.image_to_points.metrics)
        out.update({f"3d2d/{k}": v for k, v in self.points_to_image.metrics.items()})
        return out


def evaluate_split(
    *,
    image_descriptors: np.ndarray,
    image_positions: np.ndarray,
    point_descriptors: np.ndarray,
    point_positions: np.ndarray,
    radius: float = 20.0,
    recall_ns: Sequence[int] = (1, 5, 10, 15, 20),
    no_positive: NoPositivePolicy = "exclude",
    block_elements: int = DEFAULT_BLOCK_ELEMENTS,
) -> EvalResult:
    """2D->3D (image queries vs point-cloud database) and 3D->2D (the reverse) on one split."""
    common = dict(radius=radius, recall_ns=recall_ns, no_positive=no_positive, block_elements=block_elements)
    i2p = evaluate_direction(query_descriptors=image_descriptors, query_positions=image_positions,
                             database_descriptors=point_descriptors, database_positions=point_positions, **common)
    p2i = evaluate_direction(query_descriptors=point_descriptors, query_positions=point_positions,
                             database_descriptors=image_descriptors, database_positions=image_positions, **common)
    return EvalResult(image_to_points=i2p, points_to_image=p2i)
