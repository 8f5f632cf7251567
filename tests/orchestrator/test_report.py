"""The ablation table: aggregation, deltas, tests, flags and the four formats."""

from __future__ import annotations

import csv
import io
import math
import zlib
from pathlib import Path

import numpy as np
import pytest

from orchestrator import report as rp
from orchestrator import stats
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


@pytest.fixture(scope="module")
def study() -> Study:
    return parse_study(STUDY, path=Path("studies/rep.yaml"))


def _results(study: Study, *, drop: set[tuple[str, int]] = frozenset()) -> list[rp.RunResult]:
    out = []
    for run in study.runs:
        if (run.row, run.seed) in drop:
            continue
        rng = np.random.default_rng(zlib.crc32(f"{run.row}/{run.seed}".encode()))
        rank = np.where(rng.random(Q) < P_HIT[run.row], 1, rng.integers(2, 40, Q))
        rank[:5] = 0  # queries without a positive: excluded
        q = rp.QueryOutcomes(query=np.arange(Q), rank=rank, top1_similarity=rng.random(Q))
        out.append(rp.RunResult(row=run.row, seed=run.seed, config_hash=run.config_hash, run_id=f"id-{run.row}",
                                metrics={}, duration_s=10.0 + run.seed, queries=q))
    return out


@pytest.fixture(scope="module")
def table(study: Study) -> rp.Report:
    return rp.compute_report(study, results=_results(study, drop={("Attn", 1), ("Attn", 2)}),
                             params={"none": 1_000_000, "Attn": 1_000_000, "Attn+Euc": 1_000_000}, n_boot=300)


def _row(table: rp.Report, name: str) -> rp.RowReport:
    return next(r for r in table.rows if r.name == name)


def test_cells_are_mean_and_std_over_seeds_of_per_query_recall(study: Study, table: rp.Report) -> None:
    res = [r for r in _results(study) if r.row == "Attn+Euc"]
    per_seed = [float(np.mean(r.queries.rank[r.queries.rank > 0] == 1)) for r in res]
    cell = _row(table, "Attn+Euc").cells["test/recall@1"]
    assert cell.n == 3 and cell.mean == pytest.approx(np.mean(per_seed))
    assert cell.std == pytest.approx(np.std(per_seed, ddof=1))
    assert cell.ci[0] < cell.mean < cell.ci[1]
    base = _row(table, "none").cells["test/recall@1"]
    assert cell.delta == pytest.approx(cell.mean - base.mean) and base.delta is None


def test_recall_at_5_counts_ranks_up_to_5(study: Study, table: rp.Report) -> None:
    res = [r for r in _results(study) if r.row == "none"]
    per_seed = [float(np.mean(r.queries.rank[r.queries.rank > 0] <= 5)) for r in res]
    assert _row(table, "none").cells["test/recall@5"].mean == pytest.approx(np.mean(per_seed))


def test_best_is_the_highest_mean(table: rp.Report) -> None:
    r1 = {r.name: r.cells["test/recall@1"] for r in table.rows}
    assert r1["Attn+Euc"].best and not r1["none"].best and not r1["Attn"].best


def test_rows_with_fewer_than_two_seeds_are_flagged(table: rp.Report) -> None:
    assert _row(table, "Attn").flagged and _row(table, "Attn").seeds == 1
    assert not _row(table, "none").flagged
    assert math.isnan(_row(table, "Attn").cells["test/recall@1"].std)


def test_significance_is_paired_and_holm_corrected(study: Study, table: rp.Report) -> None:
    big, small = _row(table, "Attn+Euc"), _row(table, "Attn")
    assert big.test == "paired-bootstrap" and big.p_value < 0.01
    assert small.p_value is not None and small.p_value > 0.05  # same hit rate: noise only
    assert [big.p_adjusted, small.p_adjusted] == pytest.approx(stats.holm([big.p_value, small.p_value]))
    assert _row(table, "none").p_value is None


def test_one_seed_each_uses_mcnemar(study: Study) -> None:
    keep = {("none", 0), ("Attn+Euc", 0)}
    drop = {(r.row, r.seed) for r in study.runs} - keep
    t = rp.compute_report(study, results=_results(study, drop=drop), n_boot=100)
    row = _row(t, "Attn+Euc")
    assert row.test == "mcnemar"
    a = next(r for r in _results(study) if (r.row, r.seed) == ("none", 0)).queries
    b = next(r for r in _results(study) if (r.row, r.seed) == ("Attn+Euc", 0)).queries
    keep_q = (a.rank > 0) & (b.rank > 0)
    assert row.p_value == pytest.approx(stats.mcnemar_exact(a=a.rank[keep_q] == 1, b=b.rank[keep_q] == 1))


def test_max_f1_per_run_matches_the_evaluation_protocol(study: Study, table: rp.Report) -> None:
    from orchestrator.evaluate import max_f1, pr_curve

    r = next(x for x in _results(study) if x.row == "none" and x.seed == 0)
    q = r.queries
    expected = max_f1(pr_curve(top1_similarity=q.top1_similarity, top1_is_positive=q.rank == 1,
                               has_positive=q.rank > 0))[0]
    assert rp.run_value(r, "test/max_f1") == pytest.approx(expected)


def test_markdown_has_switch_checks_bold_best_flags_and_references(table: rp.Report) -> None:
    md = rp.render(table, fmt="md")
    lines = [line for line in md.splitlines() if line.startswith("| ")]
    head, rows = lines[0], {line.split("|")[1].strip(): line for line in lines[1:]}
    assert "Attn" in head and "Euc" in head and "paper R@1" in head and "p (Holm)" in head
    assert "✓" in rows["Attn+Euc"] and "✓" not in rows["none (baseline)"]
    assert "**" in rows["Attn+Euc"] and "Attn †" in rows
    assert "64.16" in rows["none (baseline)"]
    assert "1.00 M" in rows["none (baseline)"]


def test_latex_escapes_and_bolds(table: rp.Report) -> None:
    tex = rp.render(table, fmt="latex")
    assert "\\begin{tabular}" in tex and "\\textbf{" in tex and "\\checkmark" in tex
    assert "$\\pm$" in tex and "±" not in tex


def test_csv_holds_raw_numbers(table: rp.Report) -> None:
    rows = list(csv.DictReader(io.StringIO(rp.render(table, fmt="csv"))))
    by = {r["row"]: r for r in rows}
    cell = _row(table, "Attn+Euc").cells["test/recall@1"]
    assert float(by["Attn+Euc"]["test/recall@1_mean"]) == pytest.approx(cell.mean)
    assert by["Attn+Euc"]["Attn"] == "1" and by["none"]["Attn"] == "0" and by["none"]["baseline"] == "1"
    assert float(by["none"]["paper_recall@1"]) == 64.16 and by["Attn"]["paper_recall@1"] == ""


def test_rich_table_renders(table: rp.Report) -> None:
    from rich.console import Console

    console = Console(width=250, record=True)
    console.print(rp.render(table, fmt="rich"))
    text = console.export_text()
    assert "Attn+Euc" in text and "†" in text


def test_unknown_format_is_rejected(table: rp.Report) -> None:
    with pytest.raises(ValueError, match="fmt"):
        rp.render(table, fmt="html")  # type: ignore[arg-type]


def test_missing_per_query_outcomes_fall_back_to_logged_metrics(study: Study) -> None:
    res = [rp.RunResult(row=r.row, seed=r.seed, config_hash=r.config_hash, run_id="x",
                        metrics={"test/recall_at_1": 0.5 + 0.1 * r.seed}, duration_s=None, queries=None)
           for r in study.runs]
    t = rp.compute_report(study, results=res, n_boot=50)
    cell = _row(t, "none").cells["test/recall@1"]
    assert cell.mean == pytest.approx(0.6) and math.isnan(cell.ci[0])
    assert _row(t, "Attn").p_value is None  # no per-query outcomes, no paired test
