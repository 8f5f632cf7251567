"""orchestrator.tune.session and .trial: tuning on real storages (journal file; PostgreSQL on loopback)
and a real MLflow SQLite store; trials run `tune_runfns.quick_run` (real MLflow runs, real epoch
callbacks, fake training) so that the orchestration is tested in seconds; test_tune_real_tiny_runs
(slow) runs the real tiny model."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import optuna
import pytest
import tune_runfns
from optuna.trial import TrialState
from tune_cases import CLI_WITH_STAND_IN, RUN_FN, assert_states_match, child_runs, optuna_trials, write_study

from orchestrator import tags as T
from orchestrator import tracking
from orchestrator import tune as tn
from orchestrator.errors import UserError
from orchestrator.storage import open_storage
from orchestrator.study import load_study, with_overrides


def test_live_view_shows_trials_and_best_so_far() -> None:
    from rich.console import Console

    from orchestrator.cli.tune import render_snapshot

    snap = tn.TuneSnapshot(name="tune:s:r", n_trials=4, steps=3, used=3, best_number=1, best_value=0.61, trials=[
        tn.TrialView(number=0, state="COMPLETE", params={"loss.euc_weight": 1.0}, value=0.5, epoch=3, worker="w0"),
        tn.TrialView(number=1, state="COMPLETE", params={"loss.euc_weight": 2.5}, value=0.61, epoch=3, worker="w0"),
        tn.TrialView(number=2, state="PRUNED", params={"loss.euc_weight": 9.0}, value=0.1, epoch=1, worker="w1"),
    ])
    console = Console(record=True, width=120)
    console.print(render_snapshot(snap))
    text = console.export_text()
    assert "trials 3/4" in text and "best so far: 0.6100 (trial 1)" in text
    assert "PRUNED" in text and "1/3" in text and "euc_weight" in text


# --------------------------------------------------------------------------- journal storage
def test_pruning_prunes_and_mlflow_matches(env: Path) -> None:
    study = load_study(write_study(env, n_trials=10, epochs=6))
    [res] = tn.run_tune(study, run_fn=RUN_FN)
    trials = optuna_trials("tt")
    assert res.budget_used == 10 and res.complete + res.pruned + res.failed == 10
    assert res.pruned > 0, [t.state for t in trials]
    assert res.epochs_saved > 0 and res.epochs_run + res.epochs_saved == 10 * 6
    assert trials[0].user_attrs.get(tn.A_DEFAULT) and trials[0].params["loss.euc_weight"] == 1.0
    assert res.default_value == pytest.approx(trials[0].values[0])
    assert_states_match(trials, child_runs("tt"))
    # the parent carries the best trial; children hang under it
    parent = tracking.get_run(res.parent_run_id)
    best = max((t for t in trials if t.state == TrialState.COMPLETE), key=lambda t: t.values[0])
    assert parent.status == "FINISHED" and parent.tags[f"{T.BEST_PREFIX}trial"] == str(best.number)
    assert float(parent.tags[f"{T.BEST_PREFIX}value"]) == pytest.approx(best.values[0])
    assert {r.tags[tracking.PARENT_TAG] for r in child_runs("tt")} == {res.parent_run_id}
    # pruned runs stopped early: fewer epochs logged than the budget
    pruned = [r for r in child_runs("tt") if r.tags[T.TRIAL_STATE] == "PRUNED"]
    assert all(len(tracking.metric_history(r.run_id, tune_runfns.LOGGED)) < 6 for r in pruned)

    # again: the budget is used up, nothing runs, the same parent run is reused
    [again] = tn.run_tune(study, run_fn=RUN_FN)
    assert again.budget_used == 10 and len(optuna_trials("tt")) == 10
    assert again.parent_run_id == res.parent_run_id
    # a larger budget continues the same study
    [more] = tn.run_tune(study, run_fn=RUN_FN, n_trials=12)
    assert more.budget_used == 12 and len(optuna_trials("tt")) == 12


def test_failing_trial_is_fail_in_both(env: Path) -> None:
    path = write_study(env, name="ff", n_trials=3, epochs=2, pruner="none")
    text = path.read_text().replace("loss.hyp_curvature: {low: 0.01, high: 0.5}",
                                    "loss.hyp_curvature: {choices: [0.1, 0.95]}")
    path.write_text(text)
    [res] = tn.run_tune(load_study(path), run_fn=RUN_FN, n_trials=4)
    trials = optuna_trials("ff")
    assert res.budget_used == 4
    assert res.failed == sum(t.params["loss.hyp_curvature"] == 0.95 for t in trials)
    assert_states_match(trials, child_runs("ff"))


def test_two_objectives_give_a_pareto_front_without_pruning(env: Path) -> None:
    path = write_study(env, name="mo", n_trials=4, epochs=3)
    path.write_text(path.read_text().replace("  objective: val/recall@1\n",
                                             "  objective: val/recall@1\n  second_objective: run/duration_s\n"))
    [res] = tn.run_tune(load_study(path), run_fn=RUN_FN)
    trials = optuna_trials("mo")
    assert res.complete == 4 and res.pruned == 0  # Optuna cannot prune a multi-objective trial
    assert all(len(t.values) == 2 and t.values[1] > 0 for t in trials)
    front = {n for n, _ in res.pareto}
    assert front and front <= {t.number for t in trials}
    assert_states_match(trials, child_runs("mo"))


def _cli(args: list[str], *, env_dir: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", CLI_WITH_STAND_IN, *args], cwd=env_dir, env=os.environ.copy(),
                            stdout=open(env_dir / "cli.log", "ab"), stderr=subprocess.STDOUT, start_new_session=True)


@pytest.mark.slow  # two CLI processes (imports) and real waiting for a mid-trial kill
def test_resume_after_kill9_counts_no_trial_twice(env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_study(env, name="kk", n_trials=5, epochs=4, pruner="none")
    monkeypatch.setenv("I2PLOC_TEST_EPOCH_S", "0.5")
    proc = _cli(["tune", "run", str(path), "-q"], env_dir=env)
    deadline = time.time() + 150
    victim = None
    try:
        while time.time() < deadline:
            time.sleep(0.5)
            if not (env / "mlruns" / "queue" / "kk.tune.journal").exists():
                continue
            try:
                trials = optuna_trials("kk")
            except KeyError:
                continue
            done = [t for t in trials if t.state.is_finished()]
            running = [t for t in trials if t.state == TrialState.RUNNING and t.user_attrs.get(tn.A_EPOCH, 0) >= 2]
            if len(done) >= 1 and running:
                victim = running[0]
                break
        assert victim is not None, (env / "cli.log").read_text()[-3000:]
        os.killpg(proc.pid, signal.SIGKILL)  # the whole tuning session, mid-trial
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert optuna_trials("kk")[victim.number].state == TrialState.RUNNING  # left behind by the dead process

    monkeypatch.setenv("I2PLOC_TEST_EPOCH_S", "0.01")
    again = _cli(["tune", "run", str(path), "-q"], env_dir=env)
    assert again.wait(timeout=240) == 0, (env / "cli.log").read_text()[-3000:]
    trials = optuna_trials("kk")
    assert tn.budget_used(trials) == 5
    assert sum(tn.counted(t) and t.state.is_finished() for t in trials) == 5
    dead = trials[victim.number]
    assert dead.state == TrialState.FAIL and dead.user_attrs[tn.A_OUTCOME] == tn.RELEASED
    [retry] = [t for t in trials if t.user_attrs.get(tn.A_RETRY_OF) == victim.number]
    assert retry.params == victim.params and retry.user_attrs[tn.A_KEY] == victim.user_attrs[tn.A_KEY]
    assert retry.state == TrialState.COMPLETE
    # resumed from its checkpoint: the epochs before the kill were not trained again
    key = victim.user_attrs[tn.A_KEY]
    epochs = [int(line.split()[3]) for line in (env / "epochs.log").read_text().splitlines()
              if line.split()[1] == key]
    assert sorted(set(epochs)) == [1, 2, 3, 4] and len(epochs) <= 5, epochs
    runs = child_runs("kk")
    assert_states_match(trials, runs)
    # one MLflow run for the killed trial and its retry (reopened, not a second run)
    assert len([r for r in runs if r.tags[T.TRIAL_KEY] == key]) == 1


# --------------------------------------------------------------------------- PostgreSQL
@pytest.mark.postgres
@pytest.mark.slow  # two spawned worker processes
def test_postgres_two_workers_one_killed(env: Path, postgres_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two workers share one PostgreSQL study; one is killed -9 mid-trial; the other retries its
    trial (resumed from the checkpoint) and the budget ends exact, no trial counted twice."""
    import threading

    # SQLAlchemy 2.1 maps a bare postgresql:// to psycopg 3, which is not installed; name the driver.
    url = postgres_url.replace("postgresql://", "postgresql+psycopg2://", 1)
    monkeypatch.setenv("I2PLOC_TEST_EPOCH_S", "0.8")
    name = f"pg{uuid.uuid4().hex[:8]}"  # the server may outlive this session (.ci/run's): a fresh study
    study = load_study(write_study(env, name=name, n_trials=6, epochs=5, pruner="none"))
    results: list[tn.TuneResult] = []
    runner = threading.Thread(target=lambda: results.extend(
        tn.run_tune(study, run_fn=RUN_FN, workers=2, devices="cpu", storage=url)))
    runner.start()
    victim = None
    deadline = time.time() + 240
    qs = open_storage(url, study=name, purpose="tune")
    while victim is None and time.time() < deadline and runner.is_alive():
        time.sleep(0.2)
        try:
            trials = optuna.load_study(study_name=tn.tune_study_name(name, "full"), storage=qs.storage).get_trials()
        except KeyError:
            continue
        finished = [t for t in trials if t.state.is_finished()]
        for t in trials:
            if (t.state == TrialState.RUNNING and t.user_attrs.get(tn.A_EPOCH, 0) >= 2 and len(finished) >= 1
                    and t.user_attrs.get(tn.A_WORKER, "").endswith("/w1")):
                victim = t
                os.kill(int(t.user_attrs[tn.A_PID]), signal.SIGKILL)  # a worker process this test started
                break
    runner.join(timeout=400)
    assert victim is not None and not runner.is_alive()
    [res] = results
    trials = optuna_trials(name, storage=url)
    assert res.budget_used == 6 and res.complete + res.pruned + res.failed == 6
    assert {t.user_attrs.get(tn.A_WORKER, "").rsplit("/", 1)[-1] for t in trials} == {"w0", "w1"}  # both took trials
    dead = trials[victim.number]
    assert dead.state == TrialState.FAIL and dead.user_attrs[tn.A_OUTCOME] == tn.RELEASED
    [retry] = [t for t in trials if t.user_attrs.get(tn.A_RETRY_OF) == victim.number]
    assert retry.params == victim.params and retry.user_attrs[tn.A_WORKER].endswith("/w0")
    assert retry.state.is_finished() and tn.counted(retry)
    assert_states_match(trials, child_runs(name))
    assert len([r for r in child_runs(name) if r.tags[T.TRIAL_KEY] == victim.user_attrs[tn.A_KEY]]) == 1
    assert len({tuple(sorted(t.params.items())) for t in trials if tn.counted(t)}) == 6  # no point twice


# --------------------------------------------------------------------------- the real run
@pytest.mark.slow  # real tiny trainings
def test_tune_real_tiny_runs(env: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    """The same orchestration around the real execute_run on the tiny synthetic world."""
    from train_world import tiny_world

    world = tiny_world(tmp_path_factory)
    path = write_study(env, name="real", n_trials=3, epochs=2, pruner="median")
    path.write_text(path.read_text().replace("  preset: tiny\n", f"  preset: tiny\n  data: {{path: {world}}}\n"))
    [res] = tn.run_tune(load_study(path))  # the default run function: orchestrator.runner:execute_run
    trials = optuna_trials("real")
    assert res.budget_used == 3 and res.failed == 0, [t.user_attrs.get(tn.A_ERROR) for t in trials]
    assert trials[0].user_attrs.get(tn.A_DEFAULT) and res.default_value is not None
    assert all(0.0 <= t.values[0] <= 1.0 for t in trials if t.state == TrialState.COMPLETE)
    runs = child_runs("real")
    assert_states_match(trials, runs)
    for t in trials:
        if t.state == TrialState.COMPLETE:
            [run] = [r for r in runs if r.tags[T.TRIAL] == str(t.number)]
            # the objective is the best epoch's validation value (the best checkpoint's)
            history = [v for _, v in tracking.metric_history(run.run_id, "val/recall@1")]
            assert max(history) == pytest.approx(t.values[0])
            assert run.params["loss.euc_weight"] == str(t.params["loss.euc_weight"])
            assert run.params["train.seed"] == "1000"


def test_a_set_is_a_search_of_its_own_on_the_changed_base(env: Path) -> None:
    """`tune run --set`: the base config under the search space changes (here the trials train 2
    epochs, not 4) in a study of its own, recorded on the parent; a sampled key is refused."""
    path = write_study(env, name="ss", n_trials=2, epochs=4, pruner="none")
    plain = load_study(path)
    study = with_overrides(plain, {"train.epochs": 2})
    [res] = tn.run_tune(study, run_fn=RUN_FN)
    name = tn.targets(study)[0].name
    assert name.startswith("tune:ss:full+set:") and name != tn.targets(plain)[0].name
    assert res.complete == 2 and res.epochs_full == 2 * 2 and res.epochs_run == 4  # 2 epochs per trial, not 4
    storage = open_storage(None, study="ss", purpose="tune").storage
    assert optuna.get_all_study_names(storage=storage) == [name]
    assert json.loads(optuna.load_study(study_name=name, storage=storage).user_attrs["set"]) == {"train.epochs": 2}
    parent = tracking.get_run(res.parent_run_id)
    assert json.loads(parent.params["tune.set"]) == {"train.epochs": 2} == json.loads(parent.tags[T.SET])
    # `tune best --set` reads this search (not the plain one); --write-row keeps the --set in the row
    [best] = tn.best_params(study)
    assert best.name == name and best.trials == 2
    with pytest.raises(UserError, match="not in"):
        tn.best_params(plain)
    tn.write_row(study, row="tuned", best=best)
    assert load_study(path).rows["tuned"]["train.epochs"] == 2
    with pytest.raises(UserError, match="--set loss.temperature: a key the search space"):
        tn.targets(with_overrides(plain, {"loss.temperature": 0.1}))


def test_the_live_views_clock_runs_from_the_start_of_the_session_and_optuna_stays_quiet(
        env: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]) -> None:
    """A snapshot is taken at every poll: each carries the session's start, not its own creation
    time (the view's clock read 0 s after 45 s); resuming logs no Optuna INFO line into the view."""
    path = write_study(env, name="clk", n_trials=2, epochs=3, pruner="none")
    monkeypatch.setenv("I2PLOC_TEST_EPOCH_S", "0.2")
    snaps: list[tn.TuneSnapshot] = []
    t0 = time.time()
    tn.run_tune(load_study(path), run_fn=RUN_FN, on_update=snaps.append, poll_s=0.1)
    assert len(snaps) >= 3
    assert len({s.started for s in snaps}) == 1 and t0 <= snaps[0].started <= t0 + 10
    assert time.time() - snaps[-1].started >= 1.0  # 2 trials x 3 epochs x 0.2 s: the clock moved
    tn.run_tune(load_study(path), run_fn=RUN_FN, n_trials=3)  # resumes the existing Optuna study
    assert "Using an existing study" not in capfd.readouterr().err
