"""The evaluation protocol (DATA_AND_PROTOCOL.md section 3) as pure functions on arrays.

Query = image descriptor, database = point-cloud descriptor ("2D->3D", the reported direction);
the reverse direction ("3D->2D") is the same computation with the roles swapped. Descriptors are
L2-normalised, so the dot product is the cosine similarity. Ranking is by similarity, ties broken
by the lower database index. A database item is a positive of a query when their planar distance
is <= the radius (inclusive).

Max F1 has two definitions (`F1_DEFINITIONS`, see `pr_curve`): the paper's (the default) and the
place-recognition convention; `max_f1` is reported with its threshold and the definition is logged.

Splits with several sequences (scenes): every query is matched only against the database of its
own sequence (`query_groups` / `database_groups`), so a sequence's numbers are those it would get
evaluated alone, the pooled numbers are over the union of those per-query results, and no
query is ever ranked against another scene's submaps.

Nothing here knows about torch models, files or MLflow: the training loop computes descriptors
and hands arrays in; the results are plain numbers and per-query arrays.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_info, threadpool_limits

NoPositivePolicy = Literal["exclude", "fail"]
F1Definition = Literal["paper", "place_recognition"]
F1_DEFINITIONS: tuple[str, ...] = ("paper", "place_recognition")

# Similarities held at once per block of the rank recount (queries whose positive is beyond the
# top k): 2**24 float32 = 64 MiB (and at most QUERY_BLOCK queries per block).
DEFAULT_BLOCK_ELEMENTS = 1 << 24
# Top-k tiling, measured on a 2-core Xeon (1024 x 4096 beat 512 x 8192, 256 x 16384 and
# 2048 x 2048): a (QUERY_BLOCK x DB_TILE) float32 tile is 16 MiB, the matrix product on it runs
# near the BLAS peak, and the per-tile bookkeeping (one row maximum, a few argmax passes on the
# rows that can still improve) is small against the product. Fewer queries than threads x
# QUERY_BLOCK are split into smaller blocks (not below MIN_QUERY_BLOCK) so every thread works.
QUERY_BLOCK = 1024
MIN_QUERY_BLOCK = 64
DB_TILE = 4096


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
    # (Q,) str, the query's group (sequence) as `group_key` writes it; None without group labels.
    # The report's per-sequence intervals and paired tests select queries by it.
    sequence: np.ndarray | None = None

    def to_csv(self) -> str:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        header = ["query", "first_positive_rank", "top1_index", "top1_similarity", "top1_distance", "has_positive"]
        writer.writerow(header + (["sequence"] if self.sequence is not None else []))
        for i, row in enumerate(zip(self.query_index, self.first_positive_rank, self.top1_index, self.top1_similarity,
                                    self.top1_distance, self.has_positive, strict=True)):
            q, rank, idx, sim, dist, pos = row
            out = [int(q), int(rank), int(idx), repr(float(sim)), f"{float(dist):.3f}", int(bool(pos))]
            writer.writerow(out + ([str(self.sequence[i])] if self.sequence is not None else []))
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
    threads: int | None = None,
) -> Retrieval:
    """Rank the database for each query by dot product; keep the top k and the first positive's rank.

    The top k come from `top_k` (tiled, exact, ties to the lower index). The rank of the first
    positive is exact at any depth: when no positive is among the top k, the query's rank is
    recounted over the whole database (`_ranks_beyond`, tiled; at most `block_elements`
    similarities of such queries held at once).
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
    top_idx, top_sim = top_k(queries=q, database=db, k=k, threads=threads)
    first_rank = np.zeros(n_q, dtype=np.int64)
    num_pos = np.array([len(p) for p in positives], dtype=np.int64)
    beyond = []  # queries whose best-ranked positive is not among the top k
    for r in range(n_q):
        pos = positives[r]
        if len(pos) == 0:
            continue
        hit = np.flatnonzero(np.isin(top_idx[r], pos))
        if len(hit):
            first_rank[r] = hit[0] + 1  # the top-k order is exact, ties included
        else:
            beyond.append(r)
    if beyond:
        rows = np.asarray(beyond)
        bounds = _tile_bounds(n_db, DB_TILE)
        tile = max(hi - lo for lo, hi in bounds)
        ranks = np.zeros(len(rows), dtype=np.int64)

        def recount(start: int, stop: int) -> None:
            ranks[start:stop] = _ranks_beyond(q[rows[start:stop]], db, [positives[r] for r in rows[start:stop]],
                                              bounds=bounds)

        _run_blocks(len(rows), recount, threads=threads, max_block=max(1, min(QUERY_BLOCK, block_elements // tile)))
        # The top k said the positive ranks below k; the recount agrees (k + 1 at least) whatever
        # the BLAS does with a different block shape in the last bit.
        first_rank[rows] = np.maximum(ranks, k + 1)
    return Retrieval(top_indices=top_idx, top_similarities=top_sim, first_positive_rank=first_rank,
                     num_positives=num_pos)


def top_k(
    *,
    queries: np.ndarray,
    database: np.ndarray,
    k: int,
    threads: int | None = None,
    query_block: int = QUERY_BLOCK,
    db_tile: int = DB_TILE,
) -> tuple[np.ndarray, np.ndarray]:
    """The k most similar database items per query (dot product), best first, ties to the lower index.

    Exact: the same result as a stable sort of each full row by (-similarity, index). The
    (queries x database) matrix is never held: each block of `query_block` queries walks the
    database in tiles of about `db_tile` items (a remainder joins the last tile), keeping a running
    top k per query. Tiles arrive in increasing database index, so an item that only equals the
    current k-th value can never enter (the k-th came earlier, with a lower index): only strictly
    greater items are candidates, and rows whose tile maximum does not beat their k-th value are
    skipped after one pass. Query blocks run on `threads` threads (default: the BLAS's thread
    count) with a single-threaded BLAS each, so the bookkeeping runs beside the products.
    """
    q = np.ascontiguousarray(queries, dtype=np.float32)
    db = np.ascontiguousarray(database, dtype=np.float32)
    n_q, n_db = len(q), len(db)
    if not (1 <= k <= n_db):
        raise ValueError(f"k must be in [1, {n_db}], got {k=}")
    bounds = _tile_bounds(n_db, max(db_tile, k))
    top_idx = np.zeros((n_q, k), dtype=np.int64)
    top_sim = np.zeros((n_q, k), dtype=np.float32)

    def run_block(start: int, stop: int) -> None:
        idx, val = _top_k_tiled(q[start:stop], db, k=k, bounds=bounds)
        top_idx[start:stop], top_sim[start:stop] = idx, val

    _run_blocks(n_q, run_block, threads=threads, max_block=query_block)
    return top_idx, top_sim


def _tile_bounds(n: int, tile: int) -> list[tuple[int, int]]:
    """[lo, hi) ranges of about `tile` items covering range(n); the remainder joins the last one
    (no sliver: a 1-item tile would take the BLAS's matrix-vector path)."""
    n_tiles = max(1, n // tile)
    return [(i * tile, (i + 1) * tile if i < n_tiles - 1 else n) for i in range(n_tiles)]


def _run_blocks(n: int, fn: Callable[[int, int], None], *, threads: int | None, max_block: int) -> None:
    """fn(start, stop) over blocks of range(n) on `threads` threads (default: the BLAS's thread
    count), each with a single-threaded BLAS. Fewer rows than threads x max_block are split into
    smaller blocks (not below MIN_QUERY_BLOCK) so that every thread works."""
    wanted = threads or _blas_threads()
    block = max(1, min(max_block, max(MIN_QUERY_BLOCK, -(-n // wanted))))
    starts = range(0, n, block)
    n_threads = min(wanted, len(starts))
    if n_threads <= 1:
        for start in starts:
            fn(start, min(n, start + block))
        return
    with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(n_threads) as pool:
        list(pool.map(lambda start: fn(start, min(n, start + block)), starts))  # list(): re-raise errors here


def _blas_threads() -> int:
    counts = [int(info.get("num_threads") or 1) for info in threadpool_info() if info.get("user_api") == "blas"]
    return max(counts, default=1)


def _top_k_tiled(q: np.ndarray, db: np.ndarray, *, k: int, bounds: Sequence[tuple[int, int]]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """`top_k` for one query block over the database tiles `bounds` (see there)."""
    b = len(q)
    lo, hi = bounds[0]
    buf = np.empty((b, max(e - s for s, e in bounds)), dtype=np.float32)
    sims = buf[:, :hi - lo]
    np.matmul(q, db[lo:hi].T, out=sims)
    idx, val = _top_k_stable(sims, k=k)  # the first tile seeds every row with k exact entries
    for lo, hi in bounds[1:]:
        sims = buf[:, :hi - lo]
        np.matmul(q, db[lo:hi].T, out=sims)
        row_max = sims.max(axis=1)
        if np.isnan(row_max).any():  # max propagates NaN: one check per tile row
            raise ValueError("similarities contain NaN (descriptors must be finite)")
        rows = np.flatnonzero(row_max > val[:, -1])
        if len(rows) == 0:
            continue
        sub = sims[rows]
        while len(rows):
            # Take each row's best remaining item (argmax: the lowest index among equals) while
            # it beats the row's k-th value; insert it behind the equal values already kept.
            col = sub.argmax(axis=1)
            best = sub[np.arange(len(rows)), col]
            better = best > val[rows, -1]
            if not better.all():
                rows, sub, col, best = rows[better], sub[better], col[better], best[better]
                if len(rows) == 0:
                    break
            _insert(idx, val, rows=rows, index=col + lo, value=best)
            sub[np.arange(len(rows)), col] = -np.inf
    return idx, val


def _insert(idx: np.ndarray, val: np.ndarray, *, rows: np.ndarray, index: np.ndarray, value: np.ndarray) -> None:
    """Insert one (index, value) into each of `rows` of a sorted top k, dropping the k-th.

    The new item has a higher index than every kept one, so it goes after the kept items that are
    >= its value.
    """
    k = val.shape[1]
    v, i = val[rows], idx[rows]
    at = np.count_nonzero(v >= value[:, None], axis=1)[:, None]  # < k: the value beats the k-th
    col = np.arange(k)[None, :]
    shifted_v = np.concatenate([v[:, :1], v[:, :-1]], axis=1)
    shifted_i = np.concatenate([i[:, :1], i[:, :-1]], axis=1)
    val[rows] = np.where(col < at, v, np.where(col == at, value[:, None], shifted_v))
    idx[rows] = np.where(col < at, i, np.where(col == at, index[:, None], shifted_i))


def _ranks_beyond(q: np.ndarray, db: np.ndarray, positives: Sequence[np.ndarray], *,
                  bounds: Sequence[tuple[int, int]]) -> np.ndarray:
    """1-based rank of each query's best positive over the whole database, exact, in two sweeps.

    Sweep 1 computes the tiles that hold a positive and keeps each query's best positive (the
    highest similarity, the lower index among equals); sweep 2 computes every tile again and
    counts what ranks before it: strictly more similar, or equally similar with a lower index.
    Both sweeps make the same matrix products (same rows, same tiles), so the counts are taken
    on exactly the values that chose the positive.
    """
    m = len(q)
    rows = np.repeat(np.arange(m), [len(p) for p in positives])
    cols = np.concatenate([np.asarray(p, dtype=np.int64) for p in positives]) if m else np.zeros(0, np.int64)
    order = np.argsort(cols, kind="stable")
    rows, cols = rows[order], cols[order]
    best = np.full(m, -np.inf, dtype=np.float32)
    best_idx = np.full(m, np.iinfo(np.int64).max, dtype=np.int64)
    buf = np.empty((m, max(hi - lo for lo, hi in bounds)), dtype=np.float32)

    def tile_sims(lo: int, hi: int) -> np.ndarray:
        sims = buf[:, :hi - lo]
        np.matmul(q, db[lo:hi].T, out=sims)
        return sims

    for lo, hi in bounds:
        a, b = np.searchsorted(cols, [lo, hi])
        if a == b:
            continue
        sims = tile_sims(lo, hi)
        r, c = rows[a:b], cols[a:b]
        v = sims[r, c - lo]
        # per row: the best of this tile (highest value, then lowest index), then against the best so far
        o = np.lexsort((c, -v, r))
        r, c, v = r[o], c[o], v[o]
        first = np.r_[True, r[1:] != r[:-1]]
        r, c, v = r[first], c[first], v[first]
        better = (v > best[r]) | ((v == best[r]) & (c < best_idx[r]))
        best[r[better]], best_idx[r[better]] = v[better], c[better]
    before = np.zeros(m, dtype=np.int64)
    for lo, hi in bounds:
        sims = tile_sims(lo, hi)
        before += np.count_nonzero(sims > best[:, None], axis=1)
        ties = np.count_nonzero(sims == best[:, None], axis=1)
        before += np.where(best_idx >= hi, ties, 0)  # equal and earlier: the whole tile precedes the positive
        inside = np.flatnonzero((best_idx >= lo) & (best_idx < hi) & (ties > 1))
        for j in inside:  # the positive's own tile, with other equal items: count those before it
            before[j] += np.count_nonzero(sims[j, :best_idx[j] - lo] == best[j])
    return before + 1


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


def pr_curve(
    *,
    top1_similarity: np.ndarray,
    top1_is_positive: np.ndarray,
    has_positive: np.ndarray,
    definition: F1Definition = "paper",
) -> PRCurve:
    """Precision/recall of top-1 acceptance over thresholds = every distinct top-1 similarity.

    "paper" (the default; DATA_AND_PROTOCOL.md section 3, after Hou et al.): accept a query when
    its top-1 similarity is strictly greater than the threshold and judge only the top-1 candidate:
    TP = accepted and the top-1 is a positive (within the radius), FP = accepted and it is not,
    FN = rejected and the top-1 is a positive, TN = rejected and it is not. At the highest
    threshold nothing is accepted (precision taken as 1, recall 0, F1 0), and "greater than" never
    accepts the queries at the lowest similarity: when all top-1 similarities are equal, max F1 is 0.

    "place_recognition" (this project's earlier default, scikit-learn's thresholding): accept when
    the top-1 similarity >= the threshold; TP and FP as above, FN = rejected and the query has a
    positive anywhere in the database, TN = rejected and it has none. It reads lower at the same
    retrieval quality (a rejected query whose top-1 was wrong still counts as a miss).

    P = TP/(TP+FP), R = TP/(TP+FN) (0 when TP+FN = 0), F1 = 2PR/(P+R) (0 when P+R = 0).
    """
    if definition not in F1_DEFINITIONS:
        raise ValueError(f"definition must be one of {', '.join(F1_DEFINITIONS)}, got {definition!r}")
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
    # The last position of each run of equal similarities: where a ">=" threshold's counts are complete.
    last = np.flatnonzero(np.r_[s[1:] != s[:-1], True])
    tp_upto = np.r_[0, np.cumsum(c)]  # tp_upto[m]: correct top-1 among the m most similar
    if definition == "paper":
        accepted = np.r_[0, last[:-1] + 1]  # "> threshold": every query before the threshold's run
        tp = tp_upto[accepted]
        fp = accepted - tp
        fn = int(c.sum()) - tp
    else:
        accepted = last + 1
        tp = tp_upto[accepted]
        fp = accepted - tp
        fn = int(h.sum()) - np.r_[0, np.cumsum(h)][accepted]
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)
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
    f1: F1Definition = "paper",
    block_elements: int = DEFAULT_BLOCK_ELEMENTS,
    query_index: np.ndarray | None = None,
    query_groups: np.ndarray | None = None,
    database_groups: np.ndarray | None = None,
) -> DirectionResult:
    """The whole protocol for one direction: recall@N, max F1 (+ threshold), AP, per-query records.

    With `query_groups` / `database_groups` (one label per item, e.g. the sequence), each query is
    ranked only against the database items of its own group; records keep the original query
    order and database indices. Metric keys: "recall@N", "max_f1", "max_f1_threshold", "ap",
    "queries", "no_positive_queries".
    """
    if no_positive not in ("exclude", "fail"):
        raise ValueError(f"no_positive must be 'exclude' or 'fail', got {no_positive=}")
    if f1 not in F1_DEFINITIONS:
        raise ValueError(f"f1 must be one of {', '.join(F1_DEFINITIONS)}, got {f1!r}")
    qd = np.asarray(query_descriptors)
    dd = np.asarray(database_descriptors)
    qpos = np.asarray(query_positions, dtype=np.float64).reshape(-1, 2)
    dpos = np.asarray(database_positions, dtype=np.float64).reshape(-1, 2)
    k = max(recall_ns) if len(recall_ns) else 1
    n_q = len(qpos)
    ranks = np.zeros(n_q, dtype=np.int64)
    top1 = np.zeros(n_q, dtype=np.int64)
    top1_sim = np.zeros(n_q, dtype=np.float32)
    for q_rows, d_rows in _group_rows(n_q=n_q, n_db=len(dpos), query_groups=query_groups,
                                      database_groups=database_groups):
        positives = positive_sets(query_positions=qpos[q_rows], database_positions=dpos[d_rows], radius=radius)
        ret = retrieve(queries=qd[q_rows], database=dd[d_rows], positives=positives, k=k,
                       block_elements=block_elements)
        ranks[q_rows] = ret.first_positive_rank
        top1[q_rows] = d_rows[ret.top_indices[:, 0]]
        top1_sim[q_rows] = ret.top_similarities[:, 0]
    labels = None if query_groups is None else np.array([group_key(g) for g in np.asarray(query_groups).tolist()])
    return _summarise(ranks=ranks, top1=top1, top1_sim=top1_sim, qpos=qpos, dpos=dpos, recall_ns=recall_ns,
                      no_positive=no_positive, f1=f1, query_index=query_index, sequence=labels)


def _summarise(*, ranks: np.ndarray, top1: np.ndarray, top1_sim: np.ndarray, qpos: np.ndarray, dpos: np.ndarray,
               recall_ns: Sequence[int], no_positive: NoPositivePolicy, f1: F1Definition,
               query_index: np.ndarray | None, sequence: np.ndarray | None = None) -> DirectionResult:
    """Metrics, PR curve and records from the per-query retrieval results."""
    n_q = len(ranks)
    has = ranks > 0
    top1_dist = np.hypot(*(dpos[top1] - qpos).T) if n_q else np.zeros(0)
    curve = pr_curve(top1_similarity=top1_sim, top1_is_positive=ranks == 1, has_positive=has, definition=f1)
    best_f1, thr = max_f1(curve)
    metrics: dict[str, float] = {f"recall@{n}": v for n, v in
                                 recall_at(first_positive_rank=ranks, ns=recall_ns, no_positive=no_positive).items()}
    metrics.update(max_f1=best_f1, max_f1_threshold=thr, ap=average_precision(curve), queries=float(n_q),
                   no_positive_queries=float(np.count_nonzero(~has)))
    records = QueryRecords(
        query_index=np.arange(n_q) if query_index is None else np.asarray(query_index, dtype=np.int64),
        first_positive_rank=ranks, top1_index=top1, top1_similarity=top1_sim, top1_distance=top1_dist,
        has_positive=has, sequence=sequence,
    )
    return DirectionResult(metrics=metrics, records=records, pr=curve)


def _pooled(parts: Sequence[tuple[np.ndarray, np.ndarray, DirectionResult]], *, qpos: np.ndarray, dpos: np.ndarray,
            recall_ns: Sequence[int], no_positive: NoPositivePolicy, f1: F1Definition,
            sequence: np.ndarray) -> DirectionResult:
    """One direction over the union of per-group results (query rows, database rows, result)."""
    n_q = len(qpos)
    ranks = np.zeros(n_q, dtype=np.int64)
    top1 = np.zeros(n_q, dtype=np.int64)
    top1_sim = np.zeros(n_q, dtype=np.float32)
    for q_rows, d_rows, res in parts:
        ranks[q_rows] = res.records.first_positive_rank
        top1[q_rows] = d_rows[res.records.top1_index]
        top1_sim[q_rows] = res.records.top1_similarity
    return _summarise(ranks=ranks, top1=top1, top1_sim=top1_sim, qpos=qpos, dpos=dpos, recall_ns=recall_ns,
                      no_positive=no_positive, f1=f1, query_index=None, sequence=sequence)


def _group_rows(*, n_q: int, n_db: int, query_groups: np.ndarray | None, database_groups: np.ndarray | None
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(query rows, database rows) per group; one group of everything without labels."""
    if (query_groups is None) != (database_groups is None):
        raise ValueError("give both query_groups and database_groups, or neither")
    if query_groups is None or database_groups is None:
        return [(np.arange(n_q), np.arange(n_db))]
    qg, dg = np.asarray(query_groups), np.asarray(database_groups)
    if qg.shape != (n_q,) or dg.shape != (n_db,):
        raise ValueError(f"need one group label per item, got {qg.shape=} for {n_q} queries, {dg.shape=} for {n_db}")
    out = []
    for g in dict.fromkeys(qg.tolist()):  # first-appearance order
        d_rows = np.flatnonzero(dg == g)
        if len(d_rows) == 0:
            raise ValueError(f"group {g!r} has queries but no database item")
        out.append((np.flatnonzero(qg == g), d_rows))
    return out


@dataclass(frozen=True)
class EvalResult:
    """Both directions of one split. `metrics` keys: 2D->3D unprefixed, 3D->2D under "3d2d/".

    `per_group`: with two or more groups (sequences), each group evaluated on its own; their
    metrics appear in `metrics` under "<group>/" (see `group_key`), e.g. "2013_05_28_drive_0000_sync/recall@1".
    """

    image_to_points: DirectionResult
    points_to_image: DirectionResult
    per_group: Mapping[str, EvalResult] = field(default_factory=dict)

    @property
    def metrics(self) -> dict[str, float]:
        out = dict(self.image_to_points.metrics)
        out.update({f"3d2d/{k}": v for k, v in self.points_to_image.metrics.items()})
        for name, sub in self.per_group.items():
            out.update({f"{group_key(name)}/{k}": v for k, v in sub.metrics.items()})
        return out


def group_key(name: str) -> str:
    """A group (sequence) name as a metric-name segment: characters outside [A-Za-z0-9_.-] become "_"."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", str(name)) or "_"


def evaluate_split(
    *,
    image_descriptors: np.ndarray,
    image_positions: np.ndarray,
    point_descriptors: np.ndarray,
    point_positions: np.ndarray,
    radius: float = 20.0,
    recall_ns: Sequence[int] = (1, 5, 10, 15, 20),
    no_positive: NoPositivePolicy = "exclude",
    f1: F1Definition = "paper",
    block_elements: int = DEFAULT_BLOCK_ELEMENTS,
    image_groups: np.ndarray | None = None,
    point_groups: np.ndarray | None = None,
) -> EvalResult:
    """2D->3D (image queries vs point-cloud database) and 3D->2D (the reverse) on one split.

    With group labels (the sequence of each image / point cloud), every query is matched only
    within its own group, and with two or more groups each group is also evaluated on its own
    (`EvalResult.per_group`); the pooled numbers are over the union of the per-group rankings.
    """
    common = dict(radius=radius, recall_ns=recall_ns, no_positive=no_positive, f1=f1, block_elements=block_elements)
    img_d, img_p = np.asarray(image_descriptors), np.asarray(image_positions, dtype=np.float64).reshape(-1, 2)
    pc_d, pc_p = np.asarray(point_descriptors), np.asarray(point_positions, dtype=np.float64).reshape(-1, 2)
    groups = _group_rows(n_q=len(img_p), n_db=len(pc_p), query_groups=image_groups,
                                   database_groups=point_groups)
    if len(groups) < 2:
        i2p = evaluate_direction(query_descriptors=img_d, query_positions=img_p, database_descriptors=pc_d,
                                 database_positions=pc_p, query_groups=image_groups, database_groups=point_groups,
                                 **common)
        p2i = evaluate_direction(query_descriptors=pc_d, query_positions=pc_p, database_descriptors=img_d,
                                 database_positions=img_p, query_groups=point_groups, database_groups=image_groups,
                                 **common)
        return EvalResult(image_to_points=i2p, points_to_image=p2i)
    names = list(dict.fromkeys(np.asarray(image_groups).tolist()))
    if set(np.asarray(point_groups).tolist()) != set(names):
        raise ValueError("image and point-cloud group labels differ (every group needs both modalities)")
    per_group = {str(g): evaluate_split(image_descriptors=img_d[im], image_positions=img_p[im],
                                        point_descriptors=pc_d[pc], point_positions=pc_p[pc], **common)
                 for g, (im, pc) in zip(names, groups, strict=True)}
    pool = dict(recall_ns=recall_ns, no_positive=no_positive, f1=f1)
    keys = {g: group_key(g) for g in names}
    img_seq = np.array([keys[g] for g in np.asarray(image_groups).tolist()])
    pc_seq = np.array([keys[g] for g in np.asarray(point_groups).tolist()])
    i2p = _pooled([(im, pc, res.image_to_points) for (im, pc), res in zip(groups, per_group.values(), strict=True)],
                  qpos=img_p, dpos=pc_p, sequence=img_seq, **pool)
    p2i = _pooled([(pc, im, res.points_to_image) for (im, pc), res in zip(groups, per_group.values(), strict=True)],
                  qpos=pc_p, dpos=img_p, sequence=pc_seq, **pool)
    return EvalResult(image_to_points=i2p, points_to_image=p2i, per_group=per_group)
