"""paper-baselines compares methods at one training budget (issue 21 item 8): every row trains the
same epochs, with no wall-clock budget, and the study's description says so."""

from __future__ import annotations

from pathlib import Path

from orchestrator.study import load_study

STUDIES = Path(__file__).resolve().parents[3] / "studies"


def test_every_paper_baselines_row_trains_the_same_epochs_and_the_description_says_it() -> None:
    study = load_study(STUDIES / "paper-baselines.yaml")
    budgets = {(run.config.train.epochs, run.config.train.max_minutes) for row in study.rows
               for run in study.runs_of(row)}
    assert budgets == {(4, None)}
    assert "every row 4 epochs" in study.spec.description


def test_the_shipped_studies_count_queries_without_a_positive_as_failures() -> None:
    # the paper's denominator (DATA_AND_PROTOCOL.md section 3): no shipped study opts out of it
    for path in sorted(STUDIES.glob("*.yaml")):
        study = load_study(path)
        policies = {run.config.eval.no_positive for run in study.unique_runs()}
        assert policies == {"fail"}, path.name
