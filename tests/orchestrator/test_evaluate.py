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
    assert res.records.first_positive_rank.tolist() == [1] * 6
    assert np.allclose(res.records.top1_distance, 0.0)
    # Every top-1 similarity is 1.0: one threshold, and the paper's "greater than" accepts nothing.
    assert res.metrics["max_f1"] == 0.0 and res.metrics["max_f1_threshold"] == 1.0
    pr = ev.evaluate_direction(query_descriptors=d, query_positions=_line(6), database_descriptors=d,
                               database_positions=_line(6), recall_ns=(1, 5), f1="place_recognition")
    assert pr.metrics["max_f1"] == 1.0 and pr.metrics["ap"] == pytest.approx(1.0)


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


def test_place_recognition_f1_counts_tp_fp_fn_tn_as_that_convention_says():
    # sims 0.9 correct, 0.8 wrong (has positive), 0.7 wrong (no positive), 0.6 correct
    curve = ev.pr_curve(top1_similarity=np.array([0.9, 0.8, 0.7, 0.6]),
                        top1_is_positive=np.array([True, False, False, True]),
                        has_positive=np.array([True, True, False, True]), definition="place_recognition")
    assert curve.thresholds.tolist() == [0.9, 0.8, 0.7, 0.6]
    # t=0.9: TP1 FP0 FN2 -> P1 R1/3; t=0.8: TP1 FP1 FN1 -> P.5 R.5; t=0.7: TP1 FP2 FN1 -> P1/3 R.5;
    # t=0.6: TP2 FP2 FN0 -> P.5 R1
    assert np.allclose(curve.precision[1:], [1, 0.5, 1 / 3, 0.5])
    assert np.allclose(curve.recall[1:], [1 / 3, 0.5, 0.5, 1.0])
    f1, thr = ev.max_f1(curve)
    assert f1 == pytest.approx(2 * 0.5 * 1 / 1.5) and thr == 0.6


def test_paper_f1_accepts_above_the_threshold_and_judges_only_the_top1():
    # The same four queries. Paper: accept when sim > threshold; FN = rejected with a correct top-1,
    # TN = rejected with a wrong top-1 (whether or not the database holds a positive).
    curve = ev.pr_curve(top1_similarity=np.array([0.9, 0.8, 0.7, 0.6]),
                        top1_is_positive=np.array([True, False, False, True]),
                        has_positive=np.array([True, True, False, True]))
    assert curve.thresholds.tolist() == [0.9, 0.8, 0.7, 0.6]
    # t=0.9: nothing accepted, TP0 FP0 FN2 -> P (taken as) 1, R0, F1 0;
    # t=0.8: {0.9}: TP1 FP0 FN1 -> P1 R.5 F1 2/3; t=0.7: {0.9, 0.8}: TP1 FP1 FN1 -> P.5 R.5 F1 .5;
    # t=0.6: {0.9, 0.8, 0.7}: TP1 FP2 FN1 -> P1/3 R.5 F1 .4 (the 0.6 query itself is never accepted)
    assert np.allclose(curve.precision[1:], [1, 1, 0.5, 1 / 3])
    assert np.allclose(curve.recall[1:], [0, 0.5, 0.5, 0.5])
    assert np.allclose(curve.f1, [0, 2 / 3, 0.5, 0.4])
    f1, thr = ev.max_f1(curve)
    assert f1 == pytest.approx(2 / 3) and thr == 0.8
    # has_positive plays no part in the paper's counts
    same = ev.pr_curve(top1_similarity=np.array([0.9, 0.8, 0.7, 0.6]),
                       top1_is_positive=np.array([True, False, False, True]), has_positive=np.ones(4, bool))
    assert np.array_equal(same.f1, curve.f1)


def test_paper_f1_reads_higher_than_place_recognition_when_wrong_top1s_are_rejected():
    # 0.9 correct, 0.8 correct, 0.3 wrong top-1 but the query has a positive deeper down.
    args = dict(top1_similarity=np.array([0.9, 0.8, 0.3]), top1_is_positive=np.array([True, True, False]),
                has_positive=np.array([True, True, True]))
    paper = ev.max_f1(ev.pr_curve(**args))
    place = ev.max_f1(ev.pr_curve(**args, definition="place_recognition"))
    # paper: t=0.3 accepts {0.9, 0.8}: TP2 FP0 FN0 -> F1 1. place recognition: best at t=0.8:
    # TP2 FP0 FN1 (the rejected query has a positive) -> P1 R2/3 F1 0.8.
    assert paper == (1.0, 0.3)
    assert place[0] == pytest.approx(0.8) and place[1] == 0.8
    with pytest.raises(ValueError, match="definition"):
        ev.pr_curve(**args, definition="hou")  # type: ignore[arg-type]


def test_equal_top1_similarities_form_one_threshold():
    sims = np.array([0.5, 0.5, 0.2])
    correct = np.array([True, False, True])
    curve = ev.pr_curve(top1_similarity=sims, top1_is_positive=correct, has_positive=np.ones(3, bool),
                        definition="place_recognition")
    assert curve.thresholds.tolist() == [0.5, 0.2]
    assert np.allclose(curve.precision[1:], [0.5, 2 / 3])
    # Paper: at t=0.5 neither tied query is accepted (not greater); at t=0.2 both are: TP1 FP1 FN1.
    paper = ev.pr_curve(top1_similarity=sims, top1_is_positive=correct, has_positive=np.ones(3, bool))
    assert paper.thresholds.tolist() == [0.5, 0.2]
    assert np.allclose(paper.precision[1:], [1, 0.5]) and np.allclose(paper.recall[1:], [0, 0.5])
    assert ev.max_f1(paper) == (pytest.approx(0.5), 0.2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pr_and_ap_match_scikit_learn_where_definitions_agree(seed):
    # The definitions agree when every query with a positive has it at top-1 or has none at all:
    # then TP + FN is the number of correct queries, scikit-learn's positive count.
    rng = np.random.default_rng(seed)
    n = 60
    correct = rng.random(n) < 0.5
    sims = np.round(rng.uniform(size=n), 2)  # some ties
    curve = ev.pr_curve(top1_similarity=sims, top1_is_positive=correct, has_positive=correct,
                        definition="place_recognition")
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


def _f1_by_hand(sims, correct, has, definition):
    """Both definitions spelled out query by query (DATA_AND_PROTOCOL.md section 3)."""
    best = (0.0, float("nan"))
    for t in sorted(set(sims.tolist()), reverse=True):
        tp = fp = fn = 0
        for s, c, h in zip(sims, correct, has, strict=True):
            accepted = s > t if definition == "paper" else s >= t
            if accepted:
                tp, fp = tp + int(c), fp + int(not c)
            elif (c if definition == "paper" else h):
                fn += 1
        p = tp / (tp + fp) if tp + fp else 1.0
        r = tp / (tp + fn) if tp + fn else 0.0
        f1 = 2 * p * r / (p + r) if p + r else 0.0
        if f1 > best[0] + 1e-12:
            best = (f1, t)
    return best


@pytest.mark.parametrize("definition", ["paper", "place_recognition"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_max_f1_matches_a_query_by_query_count(definition, seed):
    rng = np.random.default_rng(seed)
    n = 40
    has = rng.random(n) < 0.8
    correct = has & (rng.random(n) < 0.6)
    sims = np.round(rng.uniform(size=n), 1)  # many ties
    f1, thr = ev.max_f1(ev.pr_curve(top1_similarity=sims, top1_is_positive=correct, has_positive=has,
                                    definition=definition))
    want_f1, want_thr = _f1_by_hand(sims, correct, has, definition)
    assert f1 == pytest.approx(want_f1) and thr == want_thr


def _reference_top_k(q: np.ndarray, db: np.ndarray, k: int) -> np.ndarray:
    """Stable sort of each full row by (-similarity, index), in float64 (exact for the test data)."""
    sims = q.astype(np.float64) @ db.T.astype(np.float64)
    return np.lexsort((np.broadcast_to(np.arange(len(db)), sims.shape), -sims), axis=-1)[:, :k]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_tiled_top_k_equals_a_full_stable_sort_with_deliberate_ties(seed):
    # Entries in quarters and few dimensions: every dot product is exact in float32 (any BLAS, any
    # blocking) and ties are everywhere, also across tile edges; a third of the database copies
    # item 0 and one query is all zeros (a row that is one big tie).
    rng = np.random.default_rng(seed)
    n, n_q, k = 3000 + 97 * seed, 150, [1, 5, 20, 37][seed]
    db = (rng.integers(-3, 4, size=(n, 6)) / 4).astype(np.float32)
    db[rng.integers(0, n, n // 3)] = db[0]
    q = (rng.integers(-3, 4, size=(n_q, 6)) / 4).astype(np.float32)
    q[7] = 0.0
    want = _reference_top_k(q, db, k)
    for threads, block, tile in [(1, 64, 256), (2, 32, 500), (2, 1024, 4096), (1, 7, 1)]:
        idx, val = ev.top_k(queries=q, database=db, k=k, threads=threads, query_block=block, db_tile=tile)
        assert np.array_equal(idx, want), (threads, block, tile)
        assert np.array_equal(val, np.take_along_axis(q @ db.T, want, axis=1))
    assert idx[7].tolist() == list(range(k))


@pytest.mark.parametrize("threads, block_elements", [(1, 1), (2, 10**9)])
def test_retrieve_ranks_equal_a_full_sort_beyond_the_top_k(threads, block_elements):
    # 13,000 items = 3 database tiles; few distinct values, so positives tie with other items
    # before, inside and after their own tile.
    rng = np.random.default_rng(5)
    n, n_q, k = 13_000, 150, 5
    db = (rng.integers(-2, 3, size=(n, 5)) / 2).astype(np.float32)
    q = (rng.integers(-2, 3, size=(n_q, 5)) / 2).astype(np.float32)
    positives = [np.sort(rng.choice(n, size=int(rng.integers(0, 4)), replace=False)) for _ in range(n_q)]
    ret = ev.retrieve(queries=q, database=db, positives=positives, k=k, block_elements=block_elements,
                      threads=threads)
    order = _reference_top_k(q, db, n)
    assert np.array_equal(ret.top_indices, order[:, :k])
    for i, pos in enumerate(positives):
        want = 1 + int(np.flatnonzero(np.isin(order[i], pos))[0]) if len(pos) else 0
        assert ret.first_positive_rank[i] == want, i
    assert (ret.first_positive_rank > k).sum() > 50  # the recount path ran for many queries


def test_non_finite_descriptors_are_an_error():
    db = np.ones((9000, 4), np.float32)
    db[8000, 2] = np.nan  # not in the first tile
    with pytest.raises(ValueError, match="NaN"):
        ev.top_k(queries=np.ones((3, 4), np.float32), database=db, k=2)


def test_groups_match_each_query_only_within_its_sequence():
    # Two sequences at the same coordinates: without groups, urban queries would retrieve the
    # identical highway descriptors (and their positions would count as positives).
    rng = np.random.default_rng(2)
    base = _unit(rng.normal(size=(8, 16)))
    img = np.concatenate([base, base])  # queries 0-7 urban, 8-15 highway
    pc = np.concatenate([base[::-1], base])  # urban database reversed: urban top-1 goes wrong
    pos = np.concatenate([_line(8), _line(8)])
    groups = np.array(["urban"] * 8 + ["highway"] * 8)
    res = ev.evaluate_split(image_descriptors=img, image_positions=pos, point_descriptors=pc, point_positions=pos,
                            recall_ns=(1,), image_groups=groups, point_groups=groups)
    assert set(res.per_group) == {"urban", "highway"}
    m = res.metrics
    assert m["highway/recall@1"] == 1.0
    assert m["urban/recall@1"] == 0.0  # matched to the reversed urban database, never to highway's copy
    assert m["recall@1"] == 0.5 and m["queries"] == 16 and m["urban/queries"] == 8
    assert {"urban/3d2d/recall@1", "highway/max_f1"} <= set(m)
    urban = res.image_to_points.records.top1_index[:8]
    assert np.all(urban < 8) and np.all(res.image_to_points.records.top1_index[8:] >= 8)
    # the pooled records are the union of the per-sequence ones (database indices mapped back)
    alone = res.per_group["highway"].image_to_points.records
    assert np.array_equal(res.image_to_points.records.top1_index[8:], alone.top1_index + 8)
    # each pooled record names its sequence (the report's per-sequence intervals select by it)
    rows = res.image_to_points.records.to_csv().splitlines()
    assert rows[0].endswith(",sequence") and rows[1].endswith(",urban") and rows[9].endswith(",highway")
    assert list(res.points_to_image.records.sequence) == ["urban"] * 8 + ["highway"] * 8
    assert "sequence" not in alone.to_csv().splitlines()[0]  # one group: no column
    with pytest.raises(ValueError, match="group"):
        ev.evaluate_split(image_descriptors=img, image_positions=pos, point_descriptors=pc, point_positions=pos,
                          image_groups=groups, point_groups=np.array(["urban"] * 16))


def test_group_key_keeps_metric_names_valid():
    assert ev.group_key("2013_05_28_drive_0000_sync") == "2013_05_28_drive_0000_sync"
    assert ev.group_key("seq 1/a") == "seq_1_a"
