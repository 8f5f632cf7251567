"""The evaluation protocol on hand-built cases (DATA_AND_PROTOCOL.md section 3)."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import average_precision_score, precision_recall_curve

from orchestrator import evaluate as ev


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _line(n: int, spacing: float = 100.0) -> np.ndarray:
    """n places on a line, `spacing` metres apart: each is a positive only of itself at 20 m."""
    return np.stack([np.arange(n) * spacing, np.zeros(n)], axis=1)


def test_positive_radius_is_inclusive_and_planar():
    q = np.array([[0.0, 0.0]])
    db = np.array([[12.0, 16.0], [20.0, 0.0], [20.0001, 0.0], [0.0, -20.0], [14.2, 14.2]])  # 20, 20, >20, 20, 20.08
    (pos,) = ev.positive_sets(query_positions=q, database_positions=db, radius=20.0)
    assert pos.tolist() == [0, 1, 3]


def test_all_correct():
    d = _unit(np.eye(6, 8))
    res = ev.evaluate_direction(query_descriptors=d, query_positions=_line(6), database_descriptors=d,
                                database_positions=_line(6), recall_ns=(1, 5))
    assert res.metrics["recall@1"] == 1.0 and res.metrics["recall@5"] == 1.0
    assert res.metrics["max_f1"] == 1.0 and res.metrics["ap"] == pytest.approx(1.0)
    assert res.records.first_positive_rank.tolist() == [1] * 6
    assert np.allclose(res.records.top1_distance, 0.0)


def test_all_wrong_gives_zero_recall_at_1_and_exact_ranks():
    # Query i is most similar to database item (i + 1) % n and least similar to its own place.
    n = 5
    db = _unit(np.eye(n))
    q = np.roll(db, -1, axis=0) * 0.9 + db * 0.1  # closest: (i+1)%n, then i itself
    q = _unit(q)
    res = ev.evaluate_direction(query_descriptors=q, query_positions=_line(n), database_descriptors=db,
                                database_positions=_line(n), recall_ns=(1, 2))
    assert res.metrics["recall@1"] == 0.0
    assert res.metrics["recall@2"] == 1.0
    assert res.records.first_positive_rank.tolist() == [2] * n
    assert res.metrics["max_f1"] == 0.0
    assert np.allclose(res.records.top1_distance, [100, 100, 100, 100, 400])  # the last wraps to item 0


def test_ties_are_broken_by_lower_database_index():
    # Every database descriptor is identical: the ranking is the database order.
    db = _unit(np.ones((6, 4)))
    q = _unit(np.ones((3, 4)))
    qpos = np.array([[0.0, 0.0], [300.0, 0.0], [500.0, 0.0]])  # positives: item 0, item 3, item 5
    res = ev.evaluate_direction(query_descriptors=q, query_positions=qpos, database_descriptors=db,
                                database_positions=_line(6), recall_ns=(1, 3, 5))
    assert res.records.top1_index.tolist() == [0, 0, 0]
    assert res.records.first_positive_rank.tolist() == [1, 4, 6]
    assert res.metrics["recall@1"] == pytest.approx(1 / 3)
    assert res.metrics["recall@5"] == pytest.approx(2 / 3)
    ret = ev.retrieve(queries=q, database=db, positives=[np.array([0])] * 3, k=4)
    assert ret.top_indices.tolist() == [[0, 1, 2, 3]] * 3


def test_ties_at_the_top_k_cut_take_the_lowest_indices():
    rng = np.random.default_rng(3)
    sims = np.round(rng.uniform(size=(50, 200)), 1).astype(np.float32)  # many exact ties
    idx, val = ev._top_k_stable(sims, k=7)
    for row in range(len(sims)):
        order = sorted(range(200), key=lambda j: (-sims[row, j], j))[:7]
        assert idx[row].tolist() == order
        assert np.array_equal(val[row], sims[row, order])


@pytest.mark.parametrize("n, k, decimals", [(3000, 5, 2), (5000, 20, 1), (2000, 3, 0)])
def test_sampled_top_k_is_exact_with_many_ties(n, k, decimals):
    # Large rows take the sampled-bound path; rounding makes ties at (and across) the cut.
    rng = np.random.default_rng(n)
    sims = np.round(rng.uniform(-1, 1, size=(6, n)), decimals).astype(np.float32)
    sims[0] = 0.5  # one row that is a single tie: the lowest indices win
    idx, val = ev._top_k_stable(sims, k=k)
    for row in range(len(sims)):
        order = np.lexsort((np.arange(n), -sims[row]))[:k]
        assert idx[row].tolist() == order.tolist()
        assert np.array_equal(val[row], sims[row, order])
    assert idx[0].tolist() == list(range(k))


def test_blocked_retrieval_matches_one_block():
    rng = np.random.default_rng(0)
    db = _unit(rng.normal(size=(300, 16)))
    q = _unit(rng.normal(size=(40, 16)))
    pos = ev.positive_sets(query_positions=rng.uniform(0, 200, (40, 2)),
                           database_positions=rng.uniform(0, 200, (300, 2)), radius=20.0)
    a = ev.retrieve(queries=q, database=db, positives=pos, k=20, block_elements=300)  # one query per block
    b = ev.retrieve(queries=q, database=db, positives=pos, k=20, block_elements=10**9)
    assert np.array_equal(a.top_indices, b.top_indices)
    assert np.array_equal(a.first_positive_rank, b.first_positive_rank)
    # The rank agrees with a full sort.
    sims = q @ db.T
    for i, p in enumerate(pos):
        if len(p):
            order = np.lexsort((np.arange(300), -sims[i]))
            assert a.first_positive_rank[i] == 1 + int(np.flatnonzero(np.isin(order, p))[0])
        else:
            assert a.first_positive_rank[i] == 0


def test_queries_without_positive_excluded_or_counted_as_failures():
    d = _unit(np.eye(4))
    qpos = np.array([[0.0, 0.0], [100.0, 0.0], [5000.0, 0.0], [6000.0, 0.0]])  # last two: no positive
    common = dict(query_descriptors=d, query_positions=qpos, database_descriptors=d, database_positions=_line(4),
                  recall_ns=(1,))
    excl = ev.evaluate_direction(**common, no_positive="exclude")
    fail = ev.evaluate_direction(**common, no_positive="fail")
    assert excl.metrics["recall@1"] == 1.0
    assert fail.metrics["recall@1"] == 0.5
    assert excl.metrics["no_positive_queries"] == 2.0
    assert excl.records.has_positive.tolist() == [True, True, False, False]
    assert excl.records.first_positive_rank.tolist() == [1, 1, 0, 0]
    with pytest.raises(ValueError, match="no_positive"):
        ev.evaluate_direction(**common, no_positive="drop")  # type: ignore[arg-type]


def test_max_f1_counts_tp_fp_fn_tn_as_the_protocol_says():
    # sims 0.9 correct, 0.8 wrong (has positive), 0.7 wrong (no positive), 0.6 correct
    curve = ev.pr_curve(top1_similarity=np.array([0.9, 0.8, 0.7, 0.6]),
                        top1_is_positive=np.array([True, False, False, True]),
                        has_positive=np.array([True, True, False, True]))
    assert curve.thresholds.tolist() == [0.9, 0.8, 0.7, 0.6]
    # t=0.9: TP1 FP0 FN2 -> P1 R1/3; t=0.8: TP1 FP1 FN1 -> P.5 R.5; t=0.7: TP1 FP2 FN1 -> P1/3 R.5;
    # t=0.6: TP2 FP2 FN0 -> P.5 R1
    assert np.allclose(curve.precision[1:], [1, 0.5, 1 / 3, 0.5])
    assert np.allclose(curve.recall[1:], [1 / 3, 0.5, 0.5, 1.0])
    f1, thr = ev.max_f1(curve)
    assert f1 == pytest.approx(2 * 0.5 * 1 / 1.5) and thr == 0.6


def test_equal_top1_similarities_form_one_threshold():
    curve = ev.pr_curve(top1_similarity=np.array([0.5, 0.5, 0.2]), top1_is_positive=np.array([True, False, True]),
                        has_positive=np.array([True, True, True]))
    assert curve.thresholds.tolist() == [0.5, 0.2]
    assert np.allclose(curve.precision[1:], [0.5, 2 / 3])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pr_and_ap_match_scikit_learn_where_definitions_agree(seed):
    # The definitions agree when every query with a positive has it at top-1 or has none at all:
    # then TP + FN is the number of correct queries, scikit-learn's positive count.
    rng = np.random.default_rng(seed)
    n = 60
    correct = rng.random(n) < 0.5
    sims = np.round(rng.uniform(size=n), 2)  # some ties
    curve = ev.pr_curve(top1_similarity=sims, top1_is_positive=correct, has_positive=correct)
    p, r, t = precision_recall_curve(correct, sims)
    # scikit-learn: ascending thresholds, last point (P=1, R=0); ours: descending, first point (P=1, R=0).
    assert np.allclose(curve.thresholds, t[::-1])
    assert np.allclose(curve.precision, p[::-1])
    assert np.allclose(curve.recall, r[::-1])
    assert ev.average_precision(curve) == pytest.approx(average_precision_score(correct, sims))


def test_both_directions_and_per_query_csv():
    rng = np.random.default_rng(1)
    base = _unit(rng.normal(size=(10, 8)))
    img = _unit(base + 0.05 * rng.normal(size=base.shape))
    res = ev.evaluate_split(image_descriptors=img, image_positions=_line(10), point_descriptors=base,
                            point_positions=_line(10))
    m = res.metrics
    assert m["recall@1"] == 1.0 and m["3d2d/recall@1"] == 1.0
    assert {"recall@20", "max_f1", "max_f1_threshold", "ap", "3d2d/max_f1"} <= set(m)
    lines = res.image_to_points.records.to_csv().splitlines()
    assert lines[0].startswith("query,first_positive_rank") and len(lines) == 11
