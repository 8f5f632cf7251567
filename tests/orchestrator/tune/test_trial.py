"""orchestrator.tune.trial: names read back from the shared storage never become paths unchecked."""

from __future__ import annotations

from pathlib import Path

from optuna.trial import TrialState
from tune_cases import RUN_FN, optuna_trials, write_study

from orchestrator import tune as tn
from orchestrator.storage import open_storage
from orchestrator.study import load_study
from orchestrator.tune.space import open_study


def test_a_trial_key_that_is_not_a_hash_is_refused_and_nothing_is_deleted(env: Path) -> None:
    """Anyone with write access to the storage could set `trial_key`; the tuner deletes the folder it
    names when a trial ends. A key that is not 12 hex digits fails the trial before it runs."""
    path = write_study(env, name="hk", n_trials=1, epochs=2, pruner="none")
    study = load_study(path)
    [target] = tn.targets(study)
    victim = env / "mlruns" / "checkpoints" / "precious"
    victim.mkdir(parents=True)
    (victim / "keep.txt").write_text("mine")
    ostudy = open_study(target, open_storage(None, study="hk", purpose="tune"))
    params = {"loss.euc_weight": 1.0, "loss.hyp_weight": 2.0, "loss.temperature": 0.05, "loss.hyp_curvature": 0.1}
    ostudy.enqueue_trial(params=params, user_attrs={tn.A_KEY: "../../../precious"})
    [res] = tn.run_tune(study, run_fn=RUN_FN, n_trials=1)
    [trial] = optuna_trials("hk")
    assert trial.state == TrialState.FAIL and "not 12 hex digits" in trial.user_attrs[tn.A_ERROR]
    assert res.budget_used == 1 and res.failed == 1
    assert (victim / "keep.txt").read_text() == "mine"
