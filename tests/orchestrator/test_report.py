"""The ablation table: aggregation, deltas, tests, marks, metric names and the four formats (pure part)."""

from __future__ import annotations

import csv
import io
import math
import zlib
from pathlib import Path

import numpy as np
import pytest

from orchestrator import report as rp
from orchestrator import stats, tags
from orchestrator.errors import UserError
from orchestrator.evaluate import max_f1, pr_curve
from orchestrator.study import Study, parse_study

STUDY = {
    "name": "rep",
    "description": "report test",
    "base": {"preset": "tiny"},
    "seeds": [0, 1, 2],
    "baseline": "none",
    "switches": {"Attn": "model.saliency", "Euc": "loss.euc_weight"},
    "rows": {
        "none": {"model.saliency": False, "loss.euc_weight": 0},
        "Attn": {"model.saliency": True, "loss.euc_weight": 0},
        "Attn+Euc": {"model.saliency": True, "loss.euc_weight": 1},
    },
    "reference": {"source": "paper Tab. 4", "values": {"none": {"recall@1": 64.16, "max_f1": 0.78}}},
}
P_HIT = {"none": 0.4, "Attn": 0.4, "Attn+Euc": 0.8}  # Attn: no real difference
Q = 200
SEQUENCES = ("urban", "highway")


@pytest.fixture(scope="module")
def study() -> Study:
    return parse_study(STUDY, path=Path("studies/rep.yaml"))


def _results(study: Study, *, drop: set[tuple[str, int]] = frozenset(), run_tags: dict[str, str] | None = None,
             epoch: int = 3) -> list[rp.RunResult]:
    out = []
    for run in study.runs:
        if (run.row, run.seed) in drop:
            continue
        rng = np.random.default_rng(zlib.crc32(f"{run.row}/{run.seed}".encode()))
        rank = np.where(rng.random(Q) < P_HIT[run.row], 1, rng.integers(2, 40, Q))
        rank[:5] = 0  # queries without a positive: excluded
        q = rp.QueryOutcomes(query=np.arange(Q), rank=rank, top1_similarity=rng.random(Q),
                             sequence=np.array([SEQUENCES[i % 2] for i in range(Q)]))
        out.append(rp.RunResult(row=run.row, seed=run.seed, config_hash=run.config_hash,
                                run_id=f"id-{run.row}-{run.seed}", metrics={"best_epoch": float(epoch)},
                                duration_s=10.0 + run.seed, queries=q, tags=dict(run_tags or {})))
    return out


@pytest.fixture(scope="module")
def table(study: Study) -> rp.Report:
    return rp.compute_report(study, results=_results(study, drop={("Attn", 1), ("Attn", 2)}),
                             params={"none": 1_000_000, "Attn": 1_000_000, "Attn+Euc": 1_000_000}, n_boot=200)


def _row(table: rp.Report, name: str) -> rp.RowReport:
    return next(r for r in table.rows if r.name == name)


def _samples(results: list[rp.RunResult], row: str, *, keep: np.ndarray | None = None) -> np.ndarray:
    runs = sorted((r for r in results if r.row == row), key=lambda r: r.seed)
    mask = keep if keep is not None else np.ones(Q, dtype=bool)
    return np.stack([(r.queries.rank[mask] == 1).astype(float) for r in runs])


def test_cells_are_mean_and_std_over_seeds_of_per_query_recall(study: Study, table: rp.Report) -> None:
    res = [r for r in _results(study) if r.row == "Attn+Euc"]
    per_seed = [float(np.mean(r.queries.rank[r.queries.rank > 0] == 1)) for r in res]
    cell = _row(table, "Attn+Euc").cells["test/recall@1"]
    assert cell.n == 3 and cell.mean == pytest.approx(np.mean(per_seed))
    assert cell.std == pytest.approx(np.std(per_seed, ddof=1))
    base = _row(table, "none").cells["test/recall@1"]
    assert cell.delta == pytest.approx(cell.mean - base.mean) and base.delta is None


def test_interval_is_the_seed_query_interval_on_the_shared_queries(study: Study, table: rp.Report) -> None:
    keep = np.arange(Q) >= 5  # the queries with a positive
    iv = stats.seed_query_interval(samples=_samples(_results(study), "Attn+Euc", keep=keep))
    assert _row(table, "Attn+Euc").cells["test/recall@1"].ci == pytest.approx((iv.low, iv.high))
    assert 0 < iv.low < iv.high < 1  # (clipped to [0, 1] where the pivot reaches beyond)


def test_recall_at_5_counts_ranks_up_to_5(study: Study, table: rp.Report) -> None:
    res = [r for r in _results(study) if r.row == "none"]
    per_seed = [float(np.mean(r.queries.rank[r.queries.rank > 0] <= 5)) for r in res]
    assert _row(table, "none").cells["test/recall@5"].mean == pytest.approx(np.mean(per_seed))


def test_best_is_the_highest_mean(table: rp.Report) -> None:
    r1 = {r.name: r.cells["test/recall@1"] for r in table.rows}
    assert r1["Attn+Euc"].best and not r1["none"].best and not r1["Attn"].best


def test_rows_with_fewer_than_two_seeds_are_flagged_and_say_seed_variance_is_missing(table: rp.Report) -> None:
    assert _row(table, "Attn").flagged and _row(table, "Attn").seeds == 1
    assert not _row(table, "none").flagged
    assert math.isnan(_row(table, "Attn").cells["test/recall@1"].std)
    assert any("seed variance is not accounted for" in n and "Attn" in n for n in table.notes)


def test_the_test_is_welch_without_recorded_shapes_and_holm_over_the_rows_tested(study: Study,
                                                                                 table: rp.Report) -> None:
    big, small = _row(table, "Attn+Euc"), _row(table, "Attn")
    assert big.test == stats.WELCH_T and big.p_value < 0.01  # runs without recorded parameter shapes: unpaired
    keep = np.arange(Q) >= 5
    results = _results(study)
    expected = stats.difference(base=_samples(results, "none", keep=keep),
                                other=_samples(results, "Attn+Euc", keep=keep), paired=False)
    assert big.p_value == pytest.approx(expected.p_value)
    assert big.delta_ci == pytest.approx((expected.low, expected.high))
    assert big.delta_ci[0] < big.cells["test/recall@1"].delta < big.delta_ci[1]
    # one seed (Attn): Delta, but no interval, no p and no star for the module effect
    assert small.p_value is None and small.test == "" and small.cells["test/recall@1"].delta is not None
    assert math.isnan(small.delta_ci[0]) and small.p_adjusted is None
    assert big.p_adjusted == pytest.approx(stats.holm([big.p_value])[0])
    assert _row(table, "none").p_value is None


def test_rows_with_the_same_seeds_and_recorded_shapes_are_paired(study: Study) -> None:
    results = _results(study, run_tags={tags.PARAM_SHAPES: "abc123"})
    t = rp.compute_report(study, results=results, n_boot=50)
    row = _row(t, "Attn+Euc")
    keep = np.arange(Q) >= 5
    expected = stats.difference(base=_samples(results, "none", keep=keep),
                                other=_samples(results, "Attn+Euc", keep=keep), paired=True)
    assert row.test == stats.PAIRED_T and row.p_value == pytest.approx(expected.p_value)
    assert row.delta_ci == pytest.approx((expected.low, expected.high))
    md = rp.render(t, fmt="md")
    assert "| paired |" in md and "paired-t = seed-paired t" in md
    # other shapes in one row: unpaired
    other = [rp.RunResult(**{**r.__dict__, "tags": {tags.PARAM_SHAPES: "x" if r.row == "Attn+Euc" else "abc123"}})
             for r in results]
    assert _row(rp.compute_report(study, results=other, n_boot=50), "Attn+Euc").test == stats.WELCH_T


def test_one_seed_each_gives_delta_and_a_query_level_p_without_star(study: Study) -> None:
    keep = {("none", 0), ("Attn+Euc", 0)}
    drop = {(r.row, r.seed) for r in study.runs} - keep
    t = rp.compute_report(study, results=_results(study, drop=drop), n_boot=100)
    row = _row(t, "Attn+Euc")
    assert row.test == stats.MCNEMAR_QUERIES and row.p_value is None and row.p_adjusted is None
    a = next(r for r in _results(study) if (r.row, r.seed) == ("none", 0)).queries
    b = next(r for r in _results(study) if (r.row, r.seed) == ("Attn+Euc", 0)).queries
    keep_q = (a.rank > 0) & (b.rank > 0)
    assert row.query_p == pytest.approx(stats.mcnemar_exact(a=a.rank[keep_q] == 1, b=b.rank[keep_q] == 1))
    assert row.query_p < 0.001  # a large gap: a module test would have starred it
    md = rp.render(t, fmt="md")
    line = next(x for x in md.splitlines() if x.startswith("| Attn+Euc"))
    assert "q <0.001" in line and "*" not in line.replace("**", "")
    assert any(n.startswith("q = query-level McNemar p") for n in t.notes)
    assert t.design is None  # no row has 2 seeds: no seed SD to plan with


def test_delta_and_p_are_on_the_first_metric(study: Study) -> None:
    """With max F1 first, Delta and p are max F1's (not R@1's), computed from the same per-query columns."""
    results = _results(study)
    t = rp.compute_report(study, results=results, metrics=("test/max_f1", "test/recall@1"), n_boot=100)
    assert t.compared_metric == "test/max_f1"
    row = _row(t, "Attn+Euc")
    assert row.cells["test/max_f1"].delta == pytest.approx(row.cells["test/max_f1"].mean
                                                           - _row(t, "none").cells["test/max_f1"].mean)
    r1 = rp.compute_report(study, results=results, metrics=("test/recall@1",), n_boot=100)
    assert row.p_value != pytest.approx(_row(r1, "Attn+Euc").p_value)
    assert "ΔR@1" not in rp.render(t, fmt="md") and "Δmax F1" in rp.render(t, fmt="md")


def test_max_f1_per_run_follows_the_runs_definition(study: Study) -> None:
    legacy = next(x for x in _results(study) if x.row == "none" and x.seed == 0)  # no tag: as runs were before
    paper = next(x for x in _results(study, run_tags={tags.MAX_F1_DEFINITION: "paper"}) if x.row == "none"
                 and x.seed == 0)
    q = legacy.queries
    common = dict(top1_similarity=q.top1_similarity, top1_is_positive=q.rank == 1, has_positive=q.rank > 0)
    assert rp.run_value(legacy, "test/max_f1") == pytest.approx(
        max_f1(pr_curve(**common, definition="place_recognition"))[0])
    assert rp.run_value(paper, "test/max_f1") == pytest.approx(max_f1(pr_curve(**common, definition="paper"))[0])
    assert rp.run_value(paper, "test/max_f1") != pytest.approx(rp.run_value(legacy, "test/max_f1"))


def test_the_report_says_which_max_f1_definition(study: Study) -> None:
    paper = rp.compute_report(study, results=_results(study, run_tags={tags.MAX_F1_DEFINITION: "paper"}), n_boot=50)
    assert paper.f1_definition == "paper" and any(n.startswith("max F1: the paper's definition") for n in paper.notes)
    old = rp.compute_report(study, results=_results(study), n_boot=50)
    assert any("place-recognition definition" in n for n in old.notes)


@pytest.mark.parametrize("spelling", ["recall@1", "recall_at_1", "test/recall_at_1", "test/recall@1"])
def test_every_spelling_of_a_metric_is_the_same_column(study: Study, spelling: str) -> None:
    t = rp.compute_report(study, results=_results(study), metrics=(spelling,), n_boot=50)
    assert t.metrics == ("test/recall@1",) and _row(t, "none").cells["test/recall@1"].n == 3


def test_val_means_the_selected_checkpoint_not_the_last_epoch(study: Study) -> None:
    results = [rp.RunResult(row=r.row, seed=r.seed, config_hash=r.config_hash, run_id="x", duration_s=None,
                            queries=None, metrics={"val/recall@1": 0.1, "best/val/recall@1": 0.3 + 0.1 * r.seed})
               for r in study.runs]
    t = rp.compute_report(study, results=results, metrics=("best/val/recall_at_1",), n_boot=50)
    assert t.metrics == ("val/recall@1",) and _row(t, "none").cells["val/recall@1"].mean == pytest.approx(0.4)


def test_an_unknown_metric_is_a_user_error_listing_the_known_ones(study: Study) -> None:
    with pytest.raises(UserError, match=r"did you mean 'test/recall@1'.*known: .*test/max_f1") as err:
        rp.compute_report(study, results=_results(study), metrics=("test/recal@1",))
    assert "\n" not in str(err.value)
    with pytest.raises(UserError, match="known"):
        rp.compute_report(study, results=_results(study), metrics=("test/ap",))  # not logged, not per-query


def test_selected_epochs_are_shown_and_the_untrained_checkpoint_is_marked(study: Study) -> None:
    t = rp.compute_report(study, results=_results(study, epoch=0), n_boot=50)
    row = _row(t, "none")
    assert row.epochs == (0, 0, 0) and rp.MARKS["U"] and "U" in row.marks
    md = rp.render(t, fmt="md")
    assert "| epoch |" in md.replace("| epoch | R@1", "| epoch |") and "0,0,0" in md and "U = " in md
    trained = rp.compute_report(study, results=_results(study, epoch=4), n_boot=50)
    assert "U" not in _row(trained, "none").marks and _row(trained, "none").epochs == (4, 4, 4)


def test_rows_compared_with_the_paper_without_pretrained_weights_are_marked(study: Study) -> None:
    t = rp.compute_report(study, results=_results(study, run_tags={tags.PRETRAINED: "none"}), n_boot=50)
    assert "P" in _row(t, "none").marks  # has paper values
    assert "P" not in _row(t, "Attn").marks  # no paper values to compare with


def test_rows_whose_seeds_ran_under_different_threads_are_marked(study: Study) -> None:
    results = _results(study)
    mixed = [rp.RunResult(**{**r.__dict__, "tags": {tags.TORCH_THREADS: str(1 + (r.seed == 2 and r.row == "Attn"))}})
             for r in results]
    t = rp.compute_report(study, results=mixed, n_boot=50)
    assert "N" in _row(t, "Attn").marks and "N" not in _row(t, "none").marks
    assert any(n.startswith("N = ") for n in t.notes)
    pools = ["blas:openblas=1;openmp:openmp=2", "blas:openblas=1;openmp:openmp=2;openmp:openmp=2"]
    loaded_twice = [rp.RunResult(**{**r.__dict__, "tags": {tags.BLAS_THREADS: pools[r.seed % 2]}}) for r in results]
    assert not any("N" in row.marks for row in rp.compute_report(study, results=loaded_twice, n_boot=50).rows)


def test_sequence_reports_split_the_queries_by_test_sequence(study: Study) -> None:
    results = [rp.RunResult(**{**r.__dict__, "metrics": {**r.metrics, "test/urban/recall@1": 0.5,
                                                          "test/highway/recall@1": 0.5}})
               for r in _results(study)]
    reports = rp.sequence_reports(study, results=results, metrics=("test/recall@1", "val/recall@1"), n_boot=50)
    assert [r.scope for r in reports] == ["test sequence highway", "test sequence urban"]
    urban = reports[1]
    assert urban.metrics == ("test/urban/recall@1",)
    r = next(x for x in results if x.row == "none" and x.seed == 0)
    keep = (r.queries.sequence == "urban") & (r.queries.rank > 0)
    assert rp.run_value(r, "test/urban/recall@1") == pytest.approx(np.mean(r.queries.rank[keep] == 1))
    cell = _row(urban, "none").cells["test/urban/recall@1"]
    assert math.isfinite(cell.ci[0]) and _row(urban, "Attn+Euc").p_value is not None
    text = rp.render_many(reports, fmt="csv")
    rows = list(csv.DictReader(io.StringIO(text)))
    assert {r["scope"] for r in rows} == {"test sequence highway", "test sequence urban"} and "recall@1_mean" in rows[0]
    # Holm over rows x sequences: one family of 2 rows x 2 sequences, not 2 families of 2
    tested = [(t, r) for t in reports for r in t.rows if r.p_value is not None]
    assert len(tested) == 4
    assert [r.p_adjusted for _, r in tested] == pytest.approx(stats.holm([r.p_value for _, r in tested]))
    assert all("Holm-corrected over 4 comparisons (rows x 2 test sequences)" in " ".join(t.notes) for t in reports)
    assert all(t.design is not None and t.design.comparisons == 4 for t in reports)


def test_sequence_reports_without_per_sequence_metrics_are_a_user_error(study: Study) -> None:
    plain = [rp.RunResult(**{**r.__dict__, "queries": None}) for r in _results(study)]
    with pytest.raises(UserError, match="per-sequence"):
        rp.sequence_reports(study, results=plain)


def test_markdown_has_switch_checks_bold_best_flags_references_and_run_ids(table: rp.Report) -> None:
    md = rp.render(table, fmt="md")
    lines = [line for line in md.splitlines() if line.startswith("| ")]
    head, rows = lines[0], {line.split("|")[1].strip(): line for line in lines[1:]}
    assert "Attn" in head and "Euc" in head and "paper R@1" in head and "p (Holm)" in head and "ΔR@1" in head
    assert "✓" in rows["Attn+Euc"] and "✓" not in rows["none (baseline)"]
    assert "**" in rows["Attn+Euc"] and "Attn †" in rows
    assert "64.16" in rows["none (baseline)"]
    assert "1.00 M" in rows["none (baseline)"]
    runs = md.split("Runs (MLflow run ids):", 1)[1]
    assert "- Attn+Euc: id-Attn+Euc-0 (seed 0, epoch 3), id-Attn+Euc-1 (seed 1, epoch 3)" in runs


def test_latex_escapes_bolds_and_lists_run_ids(table: rp.Report) -> None:
    tex = rp.render(table, fmt="latex", latex="full")
    assert "\\begin{tabular}" in tex and "\\textbf{" in tex and "\\checkmark" in tex
    assert "$\\pm$" in tex and "±" not in tex
    assert "MLflow runs: " in tex and "id-none-2 (seed 2, epoch 3)" in tex


def test_latex_is_compact_by_default(table: rp.Report) -> None:
    """Booktabs, switch ticks, R@1 / R@5 / R@20 / max F1 each over its interval, Delta over its interval, p."""
    tex = rp.render(table, fmt="latex")
    head = next(line for line in tex.splitlines() if line.startswith(" & "))
    assert head.split(" & ") == ["", "Attn", "Euc", "R@1", "R@5", "R@20", "max F1", "$\\Delta$R@1", "p \\\\"]
    assert "\\begin{tabular}{lcccccccc}" in tex and "\\toprule" in tex and "\\bottomrule" in tex
    big = _row(table, "Attn+Euc")
    lo, hi = (x * 100 for x in big.delta_ci)
    line = next(x for x in tex.splitlines() if x.startswith("Attn+Euc"))
    assert f"\\shortstack{{{big.cells['test/recall@1'].delta * 100:+.1f}\\\\ \\scriptsize [{lo:+.1f}, {hi:+.1f}]}}" in line
    assert "\\checkmark" in line and "$\\pm$" not in tex and "Δ" not in tex
    assert "MLflow runs: " in tex
    with pytest.raises(ValueError, match="latex style"):
        rp.render(table, fmt="latex", latex="wide")  # type: ignore[arg-type]


def test_csv_holds_raw_numbers_and_run_ids(table: rp.Report) -> None:
    rows = list(csv.DictReader(io.StringIO(rp.render(table, fmt="csv"))))
    by = {r["row"]: r for r in rows}
    cell = _row(table, "Attn+Euc").cells["test/recall@1"]
    assert float(by["Attn+Euc"]["test/recall@1_mean"]) == pytest.approx(cell.mean)
    assert by["Attn+Euc"]["Attn"] == "1" and by["none"]["Attn"] == "0" and by["none"]["baseline"] == "1"
    assert float(by["none"]["paper_recall@1"]) == 64.16 and by["Attn"]["paper_recall@1"] == ""
    assert by["none"]["run_ids"].split() == ["id-none-0", "id-none-1", "id-none-2"]
    assert by["Attn"]["run_ids"] == "id-Attn-0" and by["none"]["selected_epochs"] == "3 3 3"
    assert by["none"]["compared_metric"] == "test/recall@1"


def test_rich_table_renders_without_cutting_p_values(table: rp.Report) -> None:
    from rich.console import Console

    console = Console(width=120, record=True)
    console.print(rp.render(table, fmt="rich"))
    text = console.export_text()
    assert "Attn+Euc" in text and "†" in text and "<0.001*" in text and "…" not in text
    words = set(text.split())
    row = _row(table, "Attn+Euc")
    ci = row.cells["test/recall@1"].ci
    # every number whole (wrapped at spaces only, never folded inside a number)
    assert {f"[{ci[0] * 100:.1f},", f"{ci[1] * 100:.1f}]", f"{row.cells['test/recall@1'].mean * 100:.1f}"} <= words


def test_unknown_format_is_rejected(table: rp.Report) -> None:
    with pytest.raises(ValueError, match="fmt"):
        rp.render(table, fmt="html")  # type: ignore[arg-type]


def test_missing_per_query_outcomes_fall_back_to_logged_metrics(study: Study) -> None:
    res = [rp.RunResult(row=r.row, seed=r.seed, config_hash=r.config_hash, run_id="x",
                        metrics={"test/recall@1": 0.5 + 0.1 * r.seed}, duration_s=None, queries=None)
           for r in study.runs]
    t = rp.compute_report(study, results=res, n_boot=50)
    cell = _row(t, "none").cells["test/recall@1"]
    assert cell.mean == pytest.approx(0.6) and math.isnan(cell.ci[0])
    assert _row(t, "Attn").p_value is None  # no per-query outcomes, no paired test
    assert any("no paired test" in n for n in t.notes)


def test_intervals_stay_inside_the_metrics_range(study: Study) -> None:
    """Two seeds that disagree on a small split: the pivot reaches beyond [0, 1], the cell does not."""
    runs = [r for r in study.runs if r.row == "none"][:2]
    results = [rp.RunResult(row=r.row, seed=r.seed, config_hash=r.config_hash, run_id=f"x{i}", metrics={},
                            duration_s=None, queries=rp.QueryOutcomes(query=np.arange(10), rank=np.full(10, 1 + 5 * i),
                                                                      top1_similarity=np.linspace(0, 1, 10)))
               for i, r in enumerate(runs)]
    raw = stats.seed_query_interval(samples=np.stack([np.ones(10), np.zeros(10)]))
    assert raw.low < 0 and raw.high > 1
    cell = _row(rp.compute_report(study, results=results, metrics=("test/recall@1",)), "none").cells["test/recall@1"]
    assert cell.ci == (0.0, 1.0) and cell.mean == pytest.approx(0.5)


@pytest.mark.parametrize("width", [60, 80, 120, 400])
def test_rich_table_fits_the_width_and_names_the_columns_it_leaves_out(table: rp.Report, width: int) -> None:
    from rich.console import Console

    console = Console(width=width, record=True)
    console.print(rp.render(table, fmt="rich", width=width))
    text = console.export_text()
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= width and "…" not in text
    row = _row(table, "Attn+Euc")
    lo, hi = (x * 100 for x in row.delta_ci)
    assert {f"[{lo:+.1f},", f"{hi:+.1f}]", "ΔR@1"} <= set(text.split())  # Delta and its interval always shown
    left_out = [line for line in lines if line.startswith("left out to fit")]
    if width >= 400:
        assert not left_out and "params" in text and "time/run" in text
    else:
        assert left_out and "params" in " ".join(lines[lines.index(left_out[0]):])


def test_delta_interval_in_every_text_format(table: rp.Report) -> None:
    row = _row(table, "Attn+Euc")
    lo, hi = row.delta_ci
    by = {r["row"]: r for r in csv.DictReader(io.StringIO(rp.render(table, fmt="csv")))}
    assert float(by["Attn+Euc"]["delta_ci_low"]) == pytest.approx(lo) and by["Attn+Euc"]["test"] == stats.WELCH_T
    assert by["Attn"]["delta_ci_low"] == "" and by["Attn"]["p_holm"] == ""  # one seed: Delta only
    text = f"[{lo * 100:+.1f}, {hi * 100:+.1f}]"
    md_line = next(x for x in rp.render(table, fmt="md").splitlines() if x.startswith("| Attn+Euc"))
    assert text in md_line and "| Welch |" in md_line
    assert text in rp.render(table, fmt="latex", latex="full")
    import json

    (j,) = json.loads(rp.render(table, fmt="json"))
    jrow = next(r for r in j["rows"] if r["row"] == "Attn+Euc")
    assert jrow["delta_ci"] == pytest.approx([lo, hi]) and jrow["test"] == stats.WELCH_T


def test_the_notes_state_the_estimand_the_design_and_the_no_positive_policy(study: Study, table: rp.Report) -> None:
    notes = " ".join(table.notes)
    assert "as an expected value over training seeds and test-query sets" in notes
    d = table.design
    assert d is not None and d.seeds == 3 and d.comparisons == 1  # one row has a test (Attn has one seed)
    assert d.mde == pytest.approx(stats.minimal_detectable_effect(seed_sd=d.seed_sd, seeds=3, comparisons=1))
    assert "design: minimal detectable effect on test/recall@1 at power 0.8 with 3 seeds per row" in notes
    assert f"{d.mde * 100:.1f} points" in notes
    assert "left out of Recall@N (not the paper's denominator)" in notes and "eval.no_positive=exclude" in notes
    fail = [rp.RunResult(**{**r.__dict__, "no_positive": "fail"}) for r in _results(study)]
    assert "count as failures (the paper's denominator" in " ".join(rp.compute_report(study, results=fail,
                                                                                      n_boot=50).notes)


def test_the_notes_say_which_precision_the_runs_trained_in(study: Study) -> None:
    """The same study gives other numbers in bf16 and fp32: the table says which (and when mixed)."""
    from orchestrator import tags

    fp32 = rp.compute_report(study, results=_results(study, run_tags={tags.PRECISION: "fp32"}), n_boot=50)
    assert "trained in fp32" in fp32.notes
    mixed = _results(study, run_tags={tags.PRECISION: "fp32"})
    mixed[0] = rp.RunResult(**{**mixed[0].__dict__, "tags": {tags.PRECISION: "bf16"}})
    notes = rp.compute_report(study, results=mixed, n_boot=50).notes
    assert "trained in bf16 and fp32 (mixed: rows are not comparable)" in notes
    assert not any(n.startswith("trained in") for n in rp.compute_report(study, results=_results(study), n_boot=50).notes)
