"""The work queue with real storages (journal file, PostgreSQL), real worker processes and a real
MLflow store. Runs are `study_runfns.sleepy_run` (a real MLflow run that sleeps instead of
training) so that multi-worker, kill -9 and resume behaviour is tested in seconds."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
import study_runfns
from optuna.trial import TrialState

from orchestrator import queue as q
from orchestrator import tags as T
from orchestrator import tracking
from orchestrator import workers as w
from orchestrator.errors import UserError
from orchestrator.launch import run_study
from orchestrator.storage import StorageError, open_storage
from orchestrator.study import load_study, with_overrides

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
RUN_FN = study_runfns.sleepy_run

STUDY = """\
name: qt
base: {preset: tiny, train: {epochs: EPOCHS}}
seeds: [0, 1]
baseline: a
rows:
  a: {loss.euc_weight: 0}
  b: {loss.euc_weight: 2}
"""
FAILING_ROW = "  broken: {loss.temperature: 0.123}\n"


@pytest.fixture
def ws(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A workspace: cwd with studies/, its own MLflow store, the execution log."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "studies").mkdir()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    monkeypatch.setenv("I2PLOC_TEST_LOG", str(tmp_path / "exec.log"))
    monkeypatch.setenv("I2PLOC_TEST_EPOCH_S", "0.3")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(HERE), str(REPO)]))
    (tmp_path / "exec.log").touch()
    return tmp_path


def _write_study(ws: Path, *, epochs: int, failing: bool = False, name: str = "qt") -> None:
    text = STUDY.replace("EPOCHS", str(epochs)).replace("name: qt", f"name: {name}")
    (ws / "studies" / f"{name}.yaml").write_text(text + (FAILING_ROW if failing else ""))


def _log(ws: Path) -> list[list[str]]:
    return [line.split() for line in (ws / "exec.log").read_text().splitlines() if line.strip()]


def _finished_runs(study: str) -> Counter[str]:
    return Counter(r.tags["i2ploc.config_hash"] for r in tracking.find_runs(experiment=study)
                   if r.status == "FINISHED" and "i2ploc.row" in r.tags)


# ----------------------------------------------------------------------------- storage URLs
def test_sqlite_is_refused_for_parallel_workers(tmp_path: Path) -> None:
    with pytest.raises(StorageError, match="SQLite cannot be shared by parallel workers"):
        open_storage(f"sqlite:///{tmp_path}/q.db", study="x")


@pytest.mark.parametrize("url, message", [
    ("mysql://u@h/db", "unsupported scheme 'mysql'"),
    ("postgresql://", "expected postgresql://user"),
    ("postgresql://nobody@127.0.0.1:1/none", "cannot connect"),
    ("journal://host/path.journal", "a journal file is local"),
])
def test_bad_storage_urls_are_one_line_user_errors(url: str, message: str) -> None:
    with pytest.raises(StorageError, match=message) as err:
        open_storage(url, study="x")
    assert isinstance(err.value, UserError) and "\n" not in str(err.value)


def test_default_storage_is_a_journal_file_under_mlruns(ws: Path) -> None:
    qs = open_storage(None, study="demo")
    assert qs.kind == "journal" and Path(qs.url) == Path("mlruns/queue/demo.queue.journal")


# ----------------------------------------------------------------------------- queue semantics
def test_a_waiting_trial_is_popped_once_and_duplicates_are_dropped(ws: Path) -> None:
    _write_study(ws, epochs=1)
    study = load_study("qt")
    run = study.unique_runs()[0]
    q1 = q.Queue(open_storage(None, study="qt"), study="qt")
    q2 = q.Queue(open_storage(None, study="qt"), study="qt")  # a second process's view of the same file
    q1.enqueue(run)
    q2.enqueue(run)  # e.g. two launches synced at the same moment
    first, second = q1.pop(worker="a"), q2.pop(worker="b")
    assert first is not None and second is not None and first.trial_id != second.trial_id
    assert q1.pop(worker="a") is None and q2.pop(worker="b") is None  # nothing left, nothing created
    assert not q1.is_duplicate(first) and q2.is_duplicate(second)
    assert len(q1.trials()) == 2


def test_a_dead_workers_trial_is_released_with_only_its_run(ws: Path) -> None:
    _write_study(ws, epochs=1)
    run = load_study("qt").unique_runs()[0]
    queue = q.Queue(open_storage(None, study="qt"), study="qt")
    queue.enqueue(run)
    job = queue.pop(worker="w")
    assert job is not None and not queue.is_stale(queue.storage.get_trial(job.trial_id))
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    queue.storage.set_trial_user_attr(job.trial_id, q.A_PID, dead.pid)  # as if this worker were kill -9'd
    assert queue.release_stale() == [job.number]
    old = queue.storage.get_trial(job.trial_id)
    assert old.state == TrialState.FAIL and old.user_attrs[q.A_OUTCOME] == q.RELEASED
    (copy,) = queue.trials(states=(TrialState.WAITING,))
    assert copy.user_attrs[q.A_HASH] == run.config_hash and copy.user_attrs[q.A_ATTEMPT] == 2
    assert q.A_PID not in copy.user_attrs  # the dead lease does not travel with the copy
    assert queue.release_stale() == []


def test_sync_enqueues_only_what_is_missing(ws: Path) -> None:
    _write_study(ws, epochs=1)
    runs = load_study("qt").unique_runs()
    queue = q.Queue(open_storage(None, study="qt"), study="qt")
    assert queue.sync(runs, finished={runs[0].config_hash}, retry_failed=True) == len(runs) - 1
    assert queue.sync(runs, finished=set(), retry_failed=True) == 1  # the others are already waiting


def test_a_launch_counts_only_its_own_runs_in_a_queue_shared_with_another_set(ws: Path) -> None:
    """The live view's header counted the queue's trials of every --set variant (`done 12 of 4`)."""
    _write_study(ws, epochs=1)
    plain = load_study("qt")
    variant = with_overrides(plain, {"train.epochs": 2})
    queue = q.Queue(open_storage(None, study="qt"), study="qt")
    queue.sync(plain.unique_runs(), finished=set(), retry_failed=True)
    queue.sync(variant.unique_runs(), finished=set(), retry_failed=True)
    mine = {r.config_hash for r in variant.unique_runs()}
    assert queue.counts()["pending"] == 2 * len(mine)
    assert queue.counts(only=mine) == {"done": 0, "running": 0, "pending": len(mine), "failed": 0}


def test_a_handed_back_run_is_taken_before_runs_not_started_yet(ws: Path) -> None:
    """A preempted run goes back in the queue; the next worker resumes it first (its checkpoint holds work)."""
    _write_study(ws, epochs=1)
    runs = load_study("qt").unique_runs()
    queue = q.Queue(open_storage(None, study="qt"), study="qt")
    queue.sync(runs, finished=set(), retry_failed=True)
    first = queue.pop(worker="w0")
    assert first is not None
    attrs = queue.storage.get_trial(first.trial_id).user_attrs
    assert queue.finish_trial(first.trial_id, state=TrialState.FAIL, outcome=q.PREEMPTED, error="SIGTERM")
    queue.requeue(attrs)
    again = queue.pop(worker="w1")
    assert again is not None and again.config_hash == first.config_hash and again.number > first.number
    assert queue.counts()["pending"] == len(runs) - 1 and queue.counts()["running"] == 1


def test_joining_workers_do_not_retry_failed_runs_but_a_new_launch_does(ws: Path) -> None:
    _write_study(ws, epochs=1)
    runs = load_study("qt").unique_runs()[:1]
    queue = q.Queue(open_storage(None, study="qt"), study="qt")
    queue.sync(runs, finished=set(), retry_failed=True)
    job = queue.pop(worker="w")
    assert job is not None
    queue.finish_trial(job.trial_id, state=TrialState.FAIL, outcome=q.FAILED, error="NaN loss")
    assert queue.sync(runs, finished=set(), retry_failed=False) == 0  # `study work`: leave it failed
    assert queue.counts() == {"done": 0, "running": 0, "pending": 0, "failed": 1}
    assert queue.sync(runs, finished=set(), retry_failed=True) == 1  # `study run`: try again
    assert queue.counts()["pending"] == 1


@pytest.mark.parametrize("devices, workers, expected", [
    ("cpu", 2, ["cpu", "cpu"]), ("0,1", None, ["0", "1"]), ("0,1", 3, ["0", "1", "0"]), ("cpu", None, ["cpu"]),
])
def test_devices_map_one_per_worker(devices: str, workers: int | None, expected: list[str],
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")  # two GPUs visible (indices are checked against them)
    assert w.parse_devices(devices, workers=workers) == expected


def test_bad_devices_are_user_errors() -> None:
    with pytest.raises(UserError, match="--devices"):
        w.parse_devices("gpu0", workers=None)


# ----------------------------------------------------------------------------- real workers
def _exactly_once(ws: Path, storage: str | None) -> None:
    _write_study(ws, epochs=2, failing=True)
    study = load_study("qt")
    first = run_study(study, workers=2, devices="cpu", storage=storage, run_fn=RUN_FN, log_report=False)
    good = [r.config_hash for r in study.unique_runs() if r.row != "broken"]
    broken = [r.config_hash for r in study.unique_runs() if r.row == "broken"]
    assert not first.complete and first.finished == len(good) and first.executed == len(good) + len(broken)
    assert {f[2] for f in first.failed} == set(broken)
    assert all("asked to fail" in f[3] for f in first.failed)
    assert _finished_runs("qt") == Counter(good)  # each once
    failed = [r for r in tracking.find_runs(experiment="qt") if r.status == "FAILED" and "i2ploc.row" in r.tags]
    assert sorted(r.tags["i2ploc.config_hash"] for r in failed) == sorted(broken)
    assert all(r.tags.get(tracking.ERROR_TAG) == "asked to fail" for r in failed)
    starts = Counter(h for kind, h, *_ in _log(ws) if kind == "start")
    assert starts == Counter(good + broken)
    # the parent run records the launch; its children carry row / seed / hash tags
    parents = [r for r in tracking.find_runs(experiment="qt") if r.tags.get("i2ploc.kind") == "study-launch"]
    assert len(parents) == 1 and parents[0].status == "FAILED"
    children = [r for r in tracking.find_runs(experiment="qt") if "i2ploc.row" in r.tags]
    assert {r.tags[tracking.PARENT_TAG] for r in children} == {parents[0].run_id}

    # Again: finished runs are not run again; the failed ones are retried (and fail again).
    second = run_study(study, workers=1, devices="cpu", storage=storage, run_fn=RUN_FN, log_report=False)
    assert second.executed == len(broken) and not second.complete
    assert _finished_runs("qt") == Counter(good)
    assert Counter(h for kind, h, *_ in _log(ws) if kind == "finish") == Counter(good)


def test_journal_two_workers_run_each_run_once(ws: Path) -> None:
    _exactly_once(ws, storage=None)


@pytest.mark.postgres
@pytest.mark.slow  # the PostgreSQL kill -9 test below checks exactly-once too; this adds failure + retry
def test_postgres_two_workers_run_each_run_once(ws: Path, postgres_url: str) -> None:
    _reset_pg_study(postgres_url, "qt")
    _exactly_once(ws, storage=postgres_url)


def _kill_and_resume(ws: Path, storage: str | None, name: str) -> None:
    _write_study(ws, epochs=8, name=name)
    study = load_study(name)
    code = ("import sys\nimport study_runfns\nfrom orchestrator.launch import run_study\n"
            "from orchestrator.study import load_study\n"
            f"r = run_study(load_study({name!r}), workers=2, devices='cpu', storage=sys.argv[1] or None, "
            "run_fn=study_runfns.sleepy_run, log_report=False)\nsys.exit(0 if r.complete else 1)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, storage or ""], cwd=ws)
    try:
        victim = _wait_for_progress(ws, study=name, epochs=2, timeout=120)
        os.kill(victim[1], signal.SIGKILL)  # the worker process, mid-run
        proc.wait(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # Whatever the first launch managed, `study run` again completes the study.
    again = run_study(study, workers=2, devices="cpu", storage=storage, run_fn=RUN_FN, log_report=False)
    assert again.complete
    hashes = [r.config_hash for r in study.unique_runs()]
    assert _finished_runs(name) == Counter(hashes)  # each exactly once
    assert Counter(h for kind, h, *_ in _log(ws) if kind == "finish") == Counter(hashes)
    # the killed run resumed from its checkpoint (a later start at epoch > 0) inside the same MLflow run
    resumed = [int(e) for kind, h, _pid, e in (x for x in _log(ws) if x[0] == "start") if h == victim[0]]
    assert len(resumed) == 2 and resumed[0] == 0 and resumed[1] >= 2
    runs_of_victim = [r for r in tracking.find_runs(experiment=name) if r.tags.get("i2ploc.config_hash") == victim[0]]
    assert len(runs_of_victim) == 1
    # its duration counts working time only: the attempts' sum, not the downtime between kill and resume
    (victim_run,) = runs_of_victim
    active = victim_run.metrics[T.RUN_ACTIVE]
    assert 0 < active < victim_run.end_s - victim_run.start_s
    assert all(T.RUN_ACTIVE in r.metrics for r in tracking.find_runs(experiment=name) if T.ROW in r.tags)
    # and a third launch has nothing to do
    assert run_study(study, workers=2, devices="cpu", storage=storage, run_fn=RUN_FN).executed == 0


def test_ghost_launches_are_closed_when_the_study_is_opened(ws: Path) -> None:
    """A launch parent left RUNNING by a launcher that is gone ends KILLED at the next plan or run;
    a live one (this process; a fresh heartbeat on another host) stays RUNNING."""
    import platform

    from orchestrator.launch import plan_study

    _write_study(ws, epochs=1)
    study = load_study("qt")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    here, old, now = platform.node(), time.time() - 3600, time.time()

    def launch(host: str, pid: int, beat: float) -> str:
        return tracking.start_run(experiment="qt", run_name="run", tags={
            T.KIND: T.LAUNCH_KIND, T.HOST: host, T.LAUNCH_PID: str(pid), T.HEARTBEAT: f"{beat:.0f}"}).run_id

    ghost_here, live_here = launch(here, dead.pid, now), launch(here, os.getpid(), old)
    ghost_far, live_far = launch("elsewhere", 1, old), launch("elsewhere", 1, now)
    plan_study(study)
    status = {r.run_id: r for r in tracking.find_runs(experiment="qt")}
    assert status[ghost_here].status == "KILLED" and status[ghost_far].status == "KILLED"
    assert "is gone" in status[ghost_here].tags[tracking.ERROR_TAG]
    assert status[live_here].status == "RUNNING" and status[live_far].status == "RUNNING"


def test_a_child_killed_before_its_first_checkpoint_leaves_no_second_run(ws: Path) -> None:
    """A worker that dies between creating the MLflow run and writing a checkpoint leaves a RUNNING
    run the retry cannot reopen; once the retry finishes, exactly one run per config hash is visible."""
    _write_study(ws, epochs=1)
    study = load_study("qt")
    run = study.unique_runs()[0]
    orphan = tracking.start_run(experiment="qt", run_name="a seed=0", tags={
        T.CONFIG_HASH: run.config_hash, T.ROW: run.row, T.SEED: str(run.seed), T.STUDY: "qt"}).run_id
    result = run_study(study, workers=1, devices="cpu", run_fn=RUN_FN, log_report=False)
    assert result.complete
    children = [r for r in tracking.find_runs(experiment="qt") if T.ROW in r.tags]
    assert Counter(r.tags[T.CONFIG_HASH] for r in children) == Counter(r.config_hash for r in study.unique_runs())
    assert all(r.status == "FINISHED" for r in children) and orphan not in {r.run_id for r in children}
    gone = tracking.client().get_run(orphan)  # soft-deleted: kept in the store, out of every search
    assert gone.info.lifecycle_stage == "deleted" and gone.info.status == "FAILED"


def _wait_for_progress(ws: Path, *, study: str, epochs: int, timeout: float) -> tuple[str, int]:
    """(config hash, worker pid) of the first run that reached `epochs` epochs."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        for kind, h, pid, *_ in _log(ws):
            progress = ws / "mlruns" / "checkpoints" / study / h / "epoch"
            if kind == "start" and progress.exists() and int(progress.read_text() or 0) >= epochs:
                return h, int(pid)
        time.sleep(0.1)
    raise AssertionError(f"no run reached epoch {epochs} within {timeout} s: {_log(ws)}")


def test_journal_kill9_worker_then_run_again_completes(ws: Path) -> None:
    _kill_and_resume(ws, storage=None, name="qk")


@pytest.mark.postgres
def test_postgres_kill9_worker_then_run_again_completes(ws: Path, postgres_url: str) -> None:
    _reset_pg_study(postgres_url, "qk")
    _kill_and_resume(ws, storage=postgres_url, name="qk")


def _reset_pg_study(url: str, study: str) -> None:
    """The server is shared by the session: start from an empty queue for this study."""
    import optuna

    try:
        optuna.delete_study(study_name=q.queue_name(study), storage=open_storage(url, study=study).storage)
    except KeyError:
        pass


# ----------------------------------------------------------------------------- the real run function
@pytest.mark.slow
def test_real_tiny_runs_through_two_workers_and_report(ws: Path) -> None:
    """orchestrator.runner.execute_run (the default run function) on a small synthetic world."""
    from orchestrator import report as rp
    from orchestrator.data.synth import synthesize

    synthesize(out=ws / "data", preset="tiny", sequences=3, seed=0, frames=20)
    (ws / "studies" / "real.yaml").write_text(
        "name: real\n"
        f"base: {{preset: tiny, data: {{path: '{ws / 'data'}', workers: 0}}, train: {{epochs: 1, batch_size: 4}}}}\n"
        "seeds: [0]\nbaseline: none\n"
        "rows: {none: {model.saliency: false}, attn: {model.saliency: true}}\n")
    study = load_study("real")
    result = run_study(study, workers=2, devices="cpu")
    assert result.complete and result.executed == 2, result.failed
    assert _finished_runs("real") == Counter(r.config_hash for r in study.unique_runs())
    assert run_study(study, workers=2, devices="cpu").executed == 0
    table = rp.build_report(study)
    assert all(r.seeds == 1 and r.cells["test/recall@1"].n == 1 for r in table.rows)
    assert all(math.isfinite(r.cells["test/recall@1"].ci[0]) for r in table.rows)  # per-query CSVs were read
    assert _row_params(table) and table.rows[0].p_value is None and table.rows[1].test == "mcnemar (query-level)"
    parent = next(r for r in tracking.find_runs(experiment="real") if r.tags.get("i2ploc.kind") == "study-launch")
    assert {"report.md", "report.csv", "real.yaml"} <= set(tracking.list_artifacts(parent.run_id))
    assert {"plots/study_metrics.png", "plots/study_recall.png"} <= set(tracking.list_artifacts(parent.run_id, "plots"))


def _row_params(table) -> bool:
    return all(r.params and r.params > 0 for r in table.rows)


def test_a_set_reaches_every_run_the_parent_and_the_queue(ws: Path) -> None:
    """`study run --set` runs other configs (other hashes), records the --set on the launch parent
    and on the queue; `study work` with another --set is refused before it adds anything."""
    _write_study(ws, epochs=1)
    plain = load_study("qt")
    study = with_overrides(plain, {"train.epochs": 2})
    assert all(r.config.train.epochs == 2 for r in study.runs)
    hashes = [r.config_hash for r in study.unique_runs()]
    assert set(hashes).isdisjoint(r.config_hash for r in plain.unique_runs())
    assert run_study(study, workers=1, devices="cpu", run_fn=RUN_FN, log_report=False).complete
    assert _finished_runs("qt") == Counter(hashes)
    assert Counter(int(e) for kind, _h, _pid, e in (x for x in _log(ws) if x[0] == "start")) == Counter([0] * 4)
    (parent,) = [r for r in tracking.find_runs(experiment="qt") if r.tags.get(T.KIND) == T.LAUNCH_KIND]
    assert json.loads(parent.params["study.set"]) == {"train.epochs": 2} == json.loads(parent.tags[T.SET])
    queue = q.Queue(open_storage(None, study="qt"), study="qt")
    waiting_before = len(queue.trials())
    with pytest.raises(UserError, match="with --set train.epochs=2; join it with the same --set"):
        run_study(plain, workers=1, devices="cpu", run_fn=RUN_FN, launch="work", log_report=False)
    assert len(queue.trials()) == waiting_before  # nothing was queued by the refused join
    assert run_study(study, workers=1, devices="cpu", run_fn=RUN_FN, launch="work").executed == 0  # same --set: fine
