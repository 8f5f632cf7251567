"""A trial scores its best trained epoch (epoch >= 1), never the untrained model (issue 21 item 7)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path

import pytest
from optuna.trial import TrialState
from tune_cases import optuna_trials, write_study

from orchestrator import tracking
from orchestrator import tune as tn
from orchestrator.config import RunConfig, config_hash
from orchestrator.runner import RunOutcome
from orchestrator.study import load_study
from orchestrator.tune.objective import best_trained_epoch, trained_values

UNTRAINED = 0.5  # the stand-in's epoch-0 value; every epoch of training takes 0.1 off it


def test_best_trained_epoch_skips_epoch_zero_and_non_finite_values() -> None:
    worse = [(0, 0.5), (1, 0.4), (2, 0.3)]
    assert best_trained_epoch(worse, direction="maximize") == 1
    assert best_trained_epoch(worse, direction="minimize") == 2
    assert best_trained_epoch([(0, 0.9)], direction="maximize") is None
    assert best_trained_epoch([(0, 0.9), (1, float("nan")), (2, 0.1)], direction="maximize") == 2
    assert best_trained_epoch([(1, 0.3), (2, 0.3)], direction="maximize") == 1  # earliest on ties
    assert best_trained_epoch([(2, 0.2), (2, 0.35), (1, 0.3)], direction="maximize") == 2  # a repeated epoch


def test_trained_values_read_every_epoch_metric_at_the_first_objectives_epoch() -> None:
    histories = {"val/recall@1": [(0, 0.5), (1, 0.4), (2, 0.45), (3, 0.3)],
                 "val/max_f1": [(0, 0.9), (1, 0.2), (2, 0.6), (3, 0.8)]}
    final = {"val/recall@1": 0.5, "val/max_f1": 0.9, "run/duration_s": 12.0}
    got = trained_values(histories, names=["val/recall@1", "val/max_f1", "run/duration_s"],
                         directions=["maximize", "maximize", "minimize"], final=final)
    assert got == [0.45, 0.6, 12.0]  # epoch 2: the first objective's best trained epoch, for all
    assert got[0] < UNTRAINED  # the untrained epoch-0 value (0.5, the run's "best") is not the score
    assert trained_values({"val/recall@1": [(0, 0.5)]}, names=["val/recall@1"], directions=["maximize"],
                          final=final) is None


def _worsening_run(cfg: RunConfig, *, run_dir: Path, experiment: str, run_name: str,
                   tags: Mapping[str, str] | None = None, parent_run_id: str | None = None,
                   epoch_callback: Callable[[int, Mapping[str, float]], None] | None = None,
                   quiet: bool = True) -> RunOutcome:
    """A real MLflow run whose training only makes it worse: as the real loop does, it validates the
    untrained model at epoch 0, and its selected (best) checkpoint is that epoch."""
    t0 = time.monotonic()
    tracker = tracking.start_run(experiment=experiment, run_name=run_name,
                                 tags={"i2ploc.config_hash": config_hash(cfg), **(tags or {})},
                                 parent_run_id=parent_run_id)
    for epoch in range(cfg.train.epochs + 1):
        value = UNTRAINED - 0.1 * epoch
        tracker.log_metrics({"val/recall@1": value}, step=epoch)
        tracker.flush()
        if epoch_callback:
            epoch_callback(epoch, {"val/recall@1": value, "val/queries": 200})
    tracker.terminate(status="FINISHED")
    return RunOutcome(run_id=tracker.run_id, status="FINISHED",
                      metrics={"val/recall@1": UNTRAINED, "test/recall@1": UNTRAINED, "best_epoch": 0.0},
                      error=None, duration_s=time.monotonic() - t0)


@pytest.mark.slow  # a real MLflow store and a tune session (~10-20 s on a loaded 2-core machine)
def test_a_trial_that_only_gets_worse_scores_below_the_untrained_value(env: Path) -> None:
    study = load_study(write_study(env, name="worse", n_trials=1, epochs=3, pruner="none"))
    [res] = tn.run_tune(study, run_fn=_worsening_run, n_trials=1)
    [trial] = optuna_trials("worse")
    assert trial.state == TrialState.COMPLETE and res.complete == 1
    # the best trained epoch is epoch 1 (0.4), below the untrained 0.5 that the run itself selected
    assert trial.values == [pytest.approx(UNTRAINED - 0.1)]
    assert trial.values[0] < UNTRAINED
    assert max(trial.intermediate_values.values()) == pytest.approx(trial.values[0])  # the dashboard's curve agrees
