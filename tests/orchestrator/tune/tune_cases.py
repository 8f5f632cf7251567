"""What the tuning tests share: the study file, the run function's name, and readers of the
Optuna study and the MLflow runs (imported by the tests beside it; the `env` fixture is in conftest)."""

from __future__ import annotations

from pathlib import Path

import optuna
from tune_runfns import quick_run

from orchestrator import tags as T
from orchestrator import tracking
from orchestrator import tune as tn
from orchestrator.storage import open_storage

RUN_FN = quick_run  # the tuning tests' stand-in for runner.execute_run
STATUS = {"COMPLETE": "FINISHED", "PRUNED": "KILLED", "FAIL": "FAILED"}

# The CLI runs the real runner on a real dataset; its tests swap in the stand-in run function in
# the process that runs the CLI (the tune session's one CPU worker runs in that process), and skip
# the dataset checks (the stand-in reads no dataset).
CLI_WITH_STAND_IN = (
    "import sys\n"
    "import orchestrator.preflight as preflight, orchestrator.runner as runner, tune_runfns\n"
    "runner.execute_run = tune_runfns.quick_run\n"
    "preflight.check_runs = lambda *args, **kwargs: None\n"
    "from orchestrator.cli.main import run\n"
    "sys.exit(run(sys.argv[1:]))\n"
)

STUDY = """\
# a study file with comments that --write-row must keep
name: {name}
description: tuning test
base:
  preset: tiny
  train: {{epochs: {epochs}}}
seeds: [0, 1]
baseline: none
rows:
  none: {{loss.euc_weight: 0, loss.hyp_weight: 0}}   # the baseline
  full: {{loss.euc_weight: 1, loss.hyp_weight: 2}}
# the search
tune:
  objective: val/recall@1
  n_trials: {n_trials}
  pruner: {pruner}
  rows: [full]
  seeds: [1000]
  space:
    loss.euc_weight: {{low: 0.05, high: 20, log: true}}
    loss.hyp_weight: {{low: 0.05, high: 20, log: true}}
    loss.temperature: {{low: 0.01, high: 0.5, log: true}}
    loss.hyp_curvature: {{low: 0.01, high: 0.5}}
"""



def write_study(tmp_path: Path, *, name: str = "tt", epochs: int = 6, n_trials: int = 10,
                pruner: str = "median") -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(STUDY.format(name=name, epochs=epochs, n_trials=n_trials, pruner=pruner))
    return path


def optuna_trials(study_name: str, *, row: str = "full", storage: str | None = None) -> list[optuna.trial.FrozenTrial]:
    qs = open_storage(storage, study=study_name, purpose="tune")
    return optuna.load_study(study_name=tn.tune_study_name(study_name, row), storage=qs.storage).get_trials()


def child_runs(experiment: str) -> list[tracking.RunSummary]:
    return [r for r in tracking.find_runs(experiment=experiment) if r.tags.get(T.KIND) == T.TRIAL_KIND]


def assert_states_match(trials: list[optuna.trial.FrozenTrial], runs: list[tracking.RunSummary]) -> None:
    """Every counted finished trial has exactly one child run per seed, tagged with its number and
    state, with the matching MLflow status; every other child run belongs to a released trial."""
    by_trial: dict[str, list[tracking.RunSummary]] = {}
    for r in runs:
        by_trial.setdefault(r.tags[T.TRIAL], []).append(r)
    real = [t for t in trials if tn.counted(t) and t.state.is_finished()]
    for t in real:
        rs = by_trial.get(str(t.number), [])
        assert len(rs) == 1, (t.number, t.state, [(r.run_id, r.status) for r in rs])
        assert rs[0].tags[T.TRIAL_STATE] == t.state.name
        assert rs[0].status == STATUS[t.state.name]
        for k, v in t.params.items():
            assert rs[0].tags[f"{T.PARAM_PREFIX}{k}"] == str(v)
    released = {str(t.number) for t in trials if t.user_attrs.get(tn.A_OUTCOME) == tn.RELEASED}
    stray = set(by_trial) - {str(t.number) for t in real} - released
    assert not stray, stray
    for n in released & set(by_trial):  # a run left by a dead worker that could not be resumed
        assert all(r.status == "FAILED" for r in by_trial[n])
