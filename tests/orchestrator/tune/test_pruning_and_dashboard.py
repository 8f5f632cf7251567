"""Issue 12 item 3: pruning defaults that scale with the budget and a noise floor, named
objectives, tuning in its own storage file (what optuna-dashboard opens), Optuna's plots on the
tune parent run. Real journal storages, a real MLflow SQLite store."""

from __future__ import annotations

import math
from pathlib import Path

import optuna
import pytest
from matplotlib.image import imread
from optuna.trial import TrialState
from tune_cases import RUN_FN, write_study

from orchestrator import tracking
from orchestrator import tune as tn
from orchestrator.storage import default_journal_path, open_storage
from orchestrator.study import load_study
from orchestrator.tune import plots as tplots
from orchestrator.tune.space import (
    PRUNE_MIN_EPOCH,
    VAL_QUERIES_ATTR,
    NoiseFloorPruner,
    make_pruner,
    noise_floor,
    pruner_startup,
)


def test_startup_scales_with_the_budget() -> None:
    assert [pruner_startup(n) for n in (1, 4, 12, 16, 20, 100)] == [3, 3, 3, 4, 5, 5]
    assert pruner_startup(None) == 5


def test_noise_floor_is_at_least_one_query_and_one_standard_error() -> None:
    assert noise_floor(reference=0.0, queries=78) == pytest.approx(1 / 78)
    assert noise_floor(reference=0.205, queries=78) == pytest.approx(math.sqrt(0.205 * 0.795 / 78))
    assert noise_floor(reference=0.5, queries=10_000) == pytest.approx(0.005)


def _journal_study(tmp_path: Path, *, pruner: optuna.pruners.BasePruner) -> optuna.Study:
    qs = open_storage(None, study="pp", queue_dir=tmp_path, purpose="tune")
    return optuna.create_study(study_name="tune:pp:row", storage=qs.storage, direction="maximize", pruner=pruner)


def _completed(study: optuna.Study, curves: list[list[float]]) -> None:
    for curve in curves:
        t = study.ask()
        for step, v in enumerate(curve, start=1):
            t.report(v, step)
        study.tell(t, curve[-1])


def _verdicts(study: optuna.Study, curve: list[float], *, queries: int) -> list[bool]:
    """should_prune after each reported epoch of a new trial (reporting goes on after a yes)."""
    t = study.ask()
    t.set_user_attr(VAL_QUERIES_ATTR, queries)
    out = []
    for step, v in enumerate(curve, start=1):
        t.report(v, step)
        out.append(t.should_prune())
    study.tell(t, state=TrialState.PRUNED if any(out) else TrialState.COMPLETE,
               values=None if any(out) else curve[-1])
    return out


def test_the_issue_case_is_not_pruned_but_a_real_gap_is(tmp_path: Path) -> None:
    spec = load_study(write_study(tmp_path, n_trials=4, epochs=4)).spec.tune
    pruner = make_pruner(spec, steps=4, n_trials=4)
    assert isinstance(pruner, NoiseFloorPruner)
    assert isinstance(pruner.inner, optuna.pruners.MedianPruner)
    study = _journal_study(tmp_path, pruner=pruner)
    # the issue: 0.167 against 0.205 on 78 queries (3 queries, inside the noise) was cut at epoch 1
    _completed(study, [[0.205, 0.21, 0.22, 0.22]] * 2)
    assert _verdicts(study, [0.0, 0.0, 0.0, 0.0], queries=78) == [False] * 4  # 2 complete < 3: no pruning yet
    _completed(study, [[0.205, 0.205, 0.21, 0.21]])
    assert _verdicts(study, [0.167, 0.167, 0.17, 0.18], queries=78) == [False] * 4  # within the floor
    # far below the median: pruned, but not before epoch PRUNE_MIN_EPOCH
    verdicts = _verdicts(study, [0.01, 0.02, 0.02, 0.02], queries=78)
    assert verdicts[: PRUNE_MIN_EPOCH - 1] == [False] * (PRUNE_MIN_EPOCH - 1) and verdicts[PRUNE_MIN_EPOCH - 1]
    # the same gap counts as noise when the validation split has only 5 queries
    assert _verdicts(study, [0.01, 0.02, 0.02, 0.02], queries=5) == [False] * 4


@pytest.mark.parametrize("name", ["successive_halving", "hyperband"])
def test_halving_pruners_start_at_epoch_2_and_keep_the_floor(tmp_path: Path, name: str) -> None:
    spec = load_study(write_study(tmp_path, n_trials=8, epochs=6, pruner=name)).spec.tune
    pruner = make_pruner(spec, steps=6, n_trials=8)
    assert isinstance(pruner, NoiseFloorPruner)
    study = _journal_study(tmp_path, pruner=pruner)
    _completed(study, [[0.3, 0.4, 0.5, 0.5, 0.5, 0.5]] * 4)
    assert _verdicts(study, [0.0] * 6, queries=200)[0] is False  # never at epoch 1
    assert not any(_verdicts(study, [0.29, 0.395, 0.49, 0.5, 0.5, 0.5], queries=200))  # inside one query
    assert any(_verdicts(study, [0.0] * 6, queries=200))


def test_tuning_has_its_own_journal_named_objectives_and_plots(env: Path) -> None:
    study = load_study(write_study(env, name="dd", n_trials=4, epochs=3))
    [res] = tn.run_tune(study, run_fn=RUN_FN)
    assert res.complete >= 2
    tune_file = default_journal_path("dd", purpose="tune")
    assert tune_file == Path("mlruns/queue/dd.tune.journal") and tune_file.is_file()
    assert not default_journal_path("dd").exists()  # tuning wrote no work-queue journal
    names = optuna.get_all_study_names(storage=open_storage(None, study="dd", purpose="tune").storage)
    assert names == ["tune:dd:full"]
    ostudy = optuna.load_study(study_name="tune:dd:full", storage=open_storage(None, study="dd", purpose="tune").storage)
    assert ostudy.metric_names == ["val/recall@1"]
    # Optuna's history and importance plots on the tune parent, as PNGs
    arts = tracking.list_artifacts(res.parent_run_id, tplots.PLOTS_DIR)
    assert sorted(arts) == sorted(f"{tplots.PLOTS_DIR}/{n}" for n in (tplots.HISTORY_PNG, tplots.IMPORTANCE_PNG))
    for art in arts:
        pixels = imread(tracking.download_artifact(res.parent_run_id, art, dst=env / "fetched"))
        assert pixels.shape[0] >= 300 and pixels.shape[1] >= 500 and pixels[..., :3].std() > 0.02, art
    assert tplots.PLOTS_ERROR_TAG not in tracking.get_run(res.parent_run_id).tags


def test_plots_say_why_they_are_missing(tmp_path: Path) -> None:
    study = _journal_study(tmp_path, pruner=optuna.pruners.NopPruner())
    t = study.ask({"x": optuna.distributions.FloatDistribution(0, 1)})
    study.tell(t, 0.5)
    figures, skipped = tplots.search_figures(study, objective="val/recall@1")
    assert list(figures) == [tplots.HISTORY_PNG]
    assert skipped == {tplots.IMPORTANCE_PNG: "needs 2 complete trial(s), has 1"}
    ax = figures[tplots.HISTORY_PNG].axes[0]
    assert ax.get_ylabel() == "val/recall@1"  # the objective's name, not "Objective Value"
