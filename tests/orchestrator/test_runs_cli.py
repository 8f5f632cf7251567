"""`i2ploc runs compare` over a real SQLite MLflow store written through orchestrator.tracking."""

from __future__ import annotations

import re
import sys
from collections.abc import Iterator

import pytest
from typer.testing import CliRunner

from orchestrator import tags, tracking
from orchestrator.cli import runs as runs_cli
from orchestrator.cli.main import app, main
from orchestrator.errors import UserError

STUDY = "cmp-study"
R1 = "test/recall@1"  # stored as test/recall_at_1 by orchestrator.tracking, read back as it was logged
RUNS = [  # (row, seed, saliency param, test/recall@1, test/max_f1)
    ("none", 0, "False", 0.40, 0.61),
    ("none", 1, "False", 0.42, 0.60),
    ("attn", 0, "True", 0.55, 0.72),
]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    # one store for the module: creating the SQLite schema takes seconds
    uri = f"sqlite:///{tmp_path_factory.mktemp('store') / 'mlflow.db'}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", uri)
        _fill(uri)
        yield uri


def _fill(uri: str) -> None:
    parent = tracking.start_run(experiment=STUDY, run_name="launch", uri=uri)
    for row, seed, saliency, r1, f1 in RUNS:
        t = tracking.start_run(experiment=STUDY, run_name=f"{row}-s{seed}", parent_run_id=parent.run_id, uri=uri,
                               tags={runs_cli.ROW_TAG: row, runs_cli.SEED_TAG: str(seed),
                                     runs_cli.HASH_TAG: f"hash{row}{seed}"})
        t.log_params({"model.saliency": saliency, "train.seed": str(seed), "train.epochs": "8"})
        t.log_metrics({R1: r1, "test/recall@10": min(1.0, r1 + 0.3), "test/max_f1": f1, "train/loss": 1.0,
                       "test/3d2d/recall@1": 0.1}, step=8)
        t.terminate(status="FINISHED")
    # A tuning trial of the same row in the same experiment: not a training run of the study.
    trial = tracking.start_run(experiment=STUDY, run_name="trial-3", parent_run_id=parent.run_id, uri=uri,
                               tags={runs_cli.ROW_TAG: "attn", runs_cli.SEED_TAG: "1000", tags.KIND: tags.TRIAL_KIND,
                                     runs_cli.HASH_TAG: "hashtrial"})
    trial.log_params({"model.saliency": "True", "train.seed": "1000", "train.epochs": "2", "train.lr_image": "0.01"})
    trial.log_metrics({R1: 0.77}, step=2)
    trial.terminate(status="FINISHED")
    parent.terminate(status="FINISHED")


def _out(result) -> str:
    return re.sub(r"\s+", " ", result.output)


def test_compare_lists_differing_params_and_final_metrics(store: str) -> None:
    result = CliRunner().invoke(app, ["runs", "compare", STUDY])
    assert result.exit_code == 0, result.output
    text = _out(result)
    assert "model.saliency" in text and "train.seed" in text
    assert "train.epochs" not in text  # the same in every run
    assert f"{R1}" in text and "test/max_f1" in text
    assert "train/loss" not in text  # step metrics are not final metrics
    assert "3d2d" not in text  # the reverse direction only on request
    assert text.index("test/recall@1 ") < text.index("test/recall@10")
    for *_, r1, f1 in RUNS:
        assert f"{100 * r1:.2f}" in text and f"{f1:.4g}" in text


def test_compare_shows_training_runs_unless_kind_widens_it(store: str) -> None:
    result = CliRunner().invoke(app, ["runs", "compare", STUDY])
    assert result.exit_code == 0, result.output
    text = _out(result)
    assert "3 runs" in text and "77.00" not in text and "train.lr_image" not in text
    result = CliRunner().invoke(app, ["runs", "compare", STUDY, "--kind", "trial"])
    assert result.exit_code == 0, result.output
    assert "1 runs" in _out(result) and "77.00" in _out(result)
    result = CliRunner().invoke(app, ["runs", "compare", STUDY, "--kind", "all"])
    assert result.exit_code == 0, result.output
    assert "4 runs" in _out(result) and "77.00" in _out(result) and "40.00" in _out(result)


def test_compare_rows_option_selects_rows(store: str) -> None:
    result = CliRunner().invoke(app, ["runs", "compare", STUDY, "--rows", "attn"])
    assert result.exit_code == 0, result.output
    text = _out(result)
    assert "1 runs" in text and "55.00" in text and "40.00" not in text


def test_metric_option_chooses_the_metrics(store: str) -> None:
    result = CliRunner().invoke(app, ["runs", "compare", STUDY, "--metric", "test/3d2d/*"])
    assert result.exit_code == 0, result.output
    text = _out(result)
    assert "test/3d2d/recall@1" in text and "test/max_f1" not in text


def test_select_runs_orders_by_requested_row_then_seed(store: str) -> None:
    runs = runs_cli.of_kinds(tracking.find_runs(experiment=STUDY, uri=store), [runs_cli.Kind.train])
    chosen = runs_cli.select_runs(runs, rows=["attn", "none"], study=STUDY)
    assert [(r.tags[runs_cli.ROW_TAG], r.tags[runs_cli.SEED_TAG]) for r in chosen] == [
        ("attn", "0"), ("none", "0"), ("none", "1")]
    assert runs_cli.differing_params(chosen) == ["model.saliency", "train.seed"]
    assert runs_cli.best_values(chosen, [R1, "train/loss"]) == {R1: 0.55}


def test_unknown_row_is_a_user_error_naming_the_known_rows(store: str) -> None:
    runs = tracking.find_runs(experiment=STUDY, uri=store)
    with pytest.raises(UserError, match=r"'atn'.*rows with runs: none, attn"):
        runs_cli.select_runs(runs, rows=["atn"], study=STUDY)


def test_unknown_study_exits_2_with_one_line(store: str) -> None:
    argv = sys.argv
    sys.argv = ["i2ploc", "runs", "compare", "no-such-study"]
    try:
        with pytest.raises(SystemExit) as exc:
            main()
    finally:
        sys.argv = argv
    assert exc.value.code == 2
