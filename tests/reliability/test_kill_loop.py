"""Fault injection: `i2ploc study run --workers 2` killed with SIGKILL (its whole process group:
launcher and workers) at random moments of a real tiny study, restarted each time, then left to
finish. Afterwards the tracking store must look as if nothing had happened: one visible FINISHED
run per config hash, nothing RUNNING (launch parents included), working time without the
downtime, and the numerics provenance (thread count) on every run.

Everything is real: the installed entry point in a subprocess, the default training run function
on a small prepared dataset, a SQLite MLflow store and the journal queue in a temporary folder.
The kill moments are drawn from a seeded RNG within observable phases of the launch (the store
and the checkpoint folders say which phase it is in); each kill checks that it hit its phase.
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from cli_helpers import ENTRY_POINT, group_pids, make_prepared, run_i2ploc

from orchestrator import tags as T
from orchestrator import tracking
from orchestrator import workers as w

NAME = "killloop"
SEED = 20261216  # the kill moments and downtimes
PHASE_TIMEOUT_S = 900  # a loaded 2-core CI machine needs minutes for a launch's start-up
ROWS = {"a": 0, "b": 1, "c": 2}  # loss.euc_weight per row: three configs, so a worker takes a second run


@pytest.fixture(scope="session")
def kill_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Eight frames per split: enough for batches of two, trains an epoch in seconds."""
    return make_prepared(tmp_path_factory.mktemp("kill-data") / "tiny", frames=8)


@pytest.fixture
def ws(tmp_path: Path, kill_data: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    (tmp_path / "studies").mkdir()
    rows = "".join(f"  {row}: {{loss.euc_weight: {weight}}}\n" for row, weight in ROWS.items())
    (tmp_path / "studies" / f"{NAME}.yaml").write_text(
        f"name: {NAME}\n"
        f"base: {{preset: tiny, data: {{path: '{kill_data}', workers: 0, num_points: 256}}, "
        "train: {epochs: 3, batch_size: 2}, eval: {diagnostics: false}}\n"
        "seeds: [0]\nbaseline: a\nrows:\n" + rows)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", _uri(tmp_path))
    _create_store(tmp_path)
    return tmp_path


def _uri(ws: Path) -> str:
    return f"sqlite:///{ws / 'mlruns' / 'mlflow.db'}"


def _create_store(ws: Path) -> None:
    """The store's schema made before the first launch: the watcher below reads the store while the
    launch starts, and two processes migrating one fresh SQLite file at once trip over each other."""
    (ws / "mlruns").mkdir(exist_ok=True)
    tracking.client(_uri(ws))  # opening a client creates the schema (reads alone leave a missing store alone)
    assert (ws / "mlruns" / "mlflow.db").is_file() and tracking.find_runs(experiment=NAME, uri=_uri(ws)) == []


# ----------------------------------------------------------------------------- watching a launch
@dataclass
class View:
    """What the store and the checkpoint folders show at one moment."""

    runs: list[tracking.RunSummary]
    checkpoints: dict[str, float]  # config hash -> mtime of its last.pt

    @property
    def children(self) -> list[tracking.RunSummary]:
        return [r for r in self.runs if T.ROW in r.tags]

    def finished(self) -> set[str]:
        return {r.tags[T.CONFIG_HASH] for r in self.children if r.status == "FINISHED"}


def _view(ws: Path, study: str = NAME) -> View:
    ckpt = {}
    for p in (ws / "mlruns" / "checkpoints" / study).glob("*/last.pt"):
        try:
            ckpt[p.parent.name] = p.stat().st_mtime
        except OSError:  # replaced right now (atomic write)
            pass
    return View(runs=tracking.find_runs(experiment=study, uri=_uri(ws)), checkpoints=ckpt)


@dataclass
class Launch:
    proc: subprocess.Popen
    t0: float
    log: Path

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:]


def _start(ws: Path, n: int, argv: list[str] | None = None, env: dict[str, str] | None = None) -> Launch:
    """`i2ploc study run NAME --workers 2` (or `argv`) in `ws`, in a process group of its own."""
    log = ws / f"launch-{n}.log"
    env = {**os.environ, "MLFLOW_TRACKING_URI": _uri(ws), "OMP_NUM_THREADS": "1", "COLUMNS": "200", **(env or {})}
    argv = argv or [str(ENTRY_POINT), "study", "run", NAME, "--workers", "2"]
    with log.open("w") as out:  # the child keeps its own descriptor
        proc = subprocess.Popen(argv, cwd=ws, env=env,
                                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)  # its own process group: the kill takes all of it
    return Launch(proc=proc, t0=time.time(), log=log)


def _wait_for(launch: Launch, ws: Path, ready: Callable[[View], bool], *, phase: str) -> None:
    deadline = time.time() + PHASE_TIMEOUT_S
    while time.time() < deadline:
        if ready(_view(ws)):
            return
        if launch.proc.poll() is not None:
            raise AssertionError(f"launch ended (exit {launch.proc.returncode}) before phase {phase!r}:\n"
                                 f"{launch.tail()}")
        time.sleep(0.2)
    raise AssertionError(f"phase {phase!r} not reached within {PHASE_TIMEOUT_S} s:\n{launch.tail()}")


def _kill(launch: Launch) -> float:
    """SIGKILL to the launcher and its workers at once; returns when none of them runs any more."""
    t = time.time()
    os.killpg(launch.proc.pid, signal.SIGKILL)
    launch.proc.wait(timeout=60)
    deadline = time.time() + 60
    while group_pids(launch.proc.pid):
        assert time.time() < deadline, f"processes of group {launch.proc.pid} survive SIGKILL"
        time.sleep(0.1)
    return t


# ----------------------------------------------------------------------------- the phases
@dataclass
class Ledger:
    """What the kills left behind, to be checked once the study has finished."""

    orphans: set[str] = field(default_factory=set)  # killed before their first checkpoint: must end deleted
    resumable: set[str] = field(default_factory=set)  # killed after a checkpoint: must finish in the same run
    downtimes: list[tuple[float, float]] = field(default_factory=list)  # (kill, restart)

    def classify(self, view: View) -> None:
        for r in view.children:
            if r.status != "RUNNING" or r.run_id in self.orphans | self.resumable:
                continue
            mtime = view.checkpoints.get(r.tags[T.CONFIG_HASH])
            # one worker at a time runs a config, so a checkpoint newer than this run is this run's
            (self.resumable if mtime is not None and mtime >= (r.start_s or 0) else self.orphans).add(r.run_id)


def _phases(launch: Launch, total: int) -> dict[str, tuple[Callable[[View], bool], Callable[[View], bool], float]]:
    """phase -> (ready: the phase has begun, hit: the kill landed in it, the largest random delay in s)."""
    t0, pid = launch.t0, str(launch.proc.pid)

    def started(v: View) -> list[tracking.RunSummary]:
        return [r for r in v.children if (r.start_s or 0) >= t0]

    def fresh_without_checkpoint(v: View) -> bool:
        return any(r.status == "RUNNING" and r.tags[T.CONFIG_HASH] not in v.checkpoints for r in started(v))

    def checkpointed_running(v: View) -> bool:
        done = v.finished()
        return any(r.status == "RUNNING" and v.checkpoints.get(h := r.tags[T.CONFIG_HASH], 0) >= t0 and h not in done
                   for r in v.children)

    def between_runs(v: View) -> bool:
        return any(r.status == "FINISHED" and (r.end_s or 0) >= t0 for r in v.children) and len(v.finished()) < total

    return {
        # the launch parent exists while both workers still import torch and wait at the gate
        "worker start": (lambda v: any(r.tags.get(T.LAUNCH_PID) == pid for r in v.runs),
                         lambda v: not started(v), 1.0),
        # a child run exists, its first epoch is not done
        "before the first checkpoint": (fresh_without_checkpoint, fresh_without_checkpoint, 1.0),
        # mid-run: a run has checkpointed in this launch and goes on (later epochs or its test evaluation)
        "after a checkpoint": (checkpointed_running, checkpointed_running, 1.0),
        # a run just finished, another config is still to do
        "between runs": (between_runs, between_runs, 0.3),
    }


@pytest.mark.slow  # five launches of a real study: minutes
def test_kill9_loop_leaves_one_finished_run_per_config_and_no_ghosts(ws: Path) -> None:
    from mlflow.entities import ViewType

    from orchestrator.study import load_study

    study = load_study(ws / "studies" / f"{NAME}.yaml")
    hashes = [r.config_hash for r in study.unique_runs()]
    assert len(set(hashes)) == len(ROWS)
    rng = random.Random(SEED)
    ledger = Ledger()
    t_first = time.time()
    launches = 0
    for phase in ("worker start", "before the first checkpoint", "after a checkpoint", "between runs"):
        launch = _start(ws, launches)
        launches += 1
        ready, hit, max_delay = _phases(launch, len(hashes))[phase]
        _wait_for(launch, ws, ready, phase=phase)
        time.sleep(rng.uniform(0.0, max_delay))
        t_kill = _kill(launch)
        after = _view(ws)
        assert hit(after), f"the kill meant for {phase!r} missed it: {[(r.run_name, r.status) for r in after.runs]}"
        ledger.classify(after)
        time.sleep(rng.uniform(1.0, 3.0))  # downtime: no work is done until the restart
        ledger.downtimes.append((t_kill, time.time()))

    final = _start(ws, launches)
    launches += 1
    try:
        final.proc.wait(timeout=PHASE_TIMEOUT_S)
    finally:
        if final.proc.poll() is None:
            _kill(final)
    wall = time.time() - t_first
    assert final.proc.returncode == 0, final.tail()
    assert f"{NAME}: {len(hashes)}/{len(hashes)} runs finished" in re.sub(r"\s+", " ", final.tail())
    assert ledger.orphans and ledger.resumable, ledger  # both kinds of dead attempt were made

    # ---- the store, as MLflow's own search shows it
    client = tracking.client(_uri(ws))
    exp = client.get_experiment_by_name(NAME)
    visible = client.search_runs([exp.experiment_id], run_view_type=ViewType.ACTIVE_ONLY, max_results=1000)
    children = [r for r in visible if T.ROW in r.data.tags]
    assert Counter(r.data.tags[T.CONFIG_HASH] for r in children) == Counter(hashes)  # one visible run per config
    assert {r.info.status for r in children} == {"FINISHED"}
    assert [r.info.run_name for r in visible if r.info.status == "RUNNING"] == []  # no ghost of any kind
    parents = sorted((r for r in visible if r.data.tags.get(T.KIND) == T.LAUNCH_KIND), key=lambda r: r.info.start_time)
    assert [r.info.status for r in parents] == ["KILLED"] * (launches - 1) + ["FINISHED"]
    assert all("is gone" in r.data.tags.get(T.ERROR, "") for r in parents[:-1])
    # dead attempts made before a checkpoint are closed and soft-deleted; the others resumed in place
    for run_id in ledger.orphans:
        gone = client.get_run(run_id)
        assert (gone.info.lifecycle_stage, gone.info.status) == ("deleted", "FAILED"), run_id
    assert ledger.resumable <= {r.info.run_id for r in children}

    # ---- working time: every run has it, without the downtime of the kills
    for r in children:
        active = r.data.metrics.get(T.RUN_ACTIVE)  # no "@" in the name: stored as written
        assert active is not None, f"{r.info.run_name} has no {T.RUN_ACTIVE}"
        start, end = r.info.start_time / 1000, r.info.end_time / 1000
        down = sum(max(0.0, min(b, end) - max(a, start)) for a, b in ledger.downtimes)
        assert 0 < active < wall
        if r.info.run_id in ledger.resumable:
            assert down > 0 and active < end - start - down, (r.info.run_name, active, end - start, down)

    # ---- numerics provenance: the thread count each worker trained with
    threads = str(w.cpu_threads(2))
    assert {r.data.tags.get(T.TORCH_THREADS) for r in children} == {threads}
    assert all(T.THREAD_ENV in r.data.tags for r in children)

    # ---- and what a user sees in the terminal
    res = run_i2ploc("runs", "compare", NAME, cwd=ws)
    assert res.code == 0, res.stderr
    text = re.sub(r"\s+", " ", res.stdout)
    assert f"{NAME}: {len(hashes)} runs" in text
    status = next(line for line in res.stdout.splitlines() if line.strip().lstrip("│┃| ").startswith("status"))
    assert status.count("FINISHED") == len(hashes) and "RUNNING" not in res.stdout
    assert all(text.count(h) == 1 for h in hashes)


# ----------------------------------------------------------------------------- the default suite's variant
QUICK = "killquick"
RUNFNS = Path(__file__).resolve().parents[1] / "orchestrator"  # study_runfns: a real MLflow run that sleeps


def test_one_kill9_of_launcher_and_workers_leaves_no_ghost(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same guarantees in seconds: the run function sleeps instead of training (study_runfns), the
    launch runs through orchestrator.launch.run_study in a subprocess, and one SIGKILL takes the
    launcher and both workers while two runs are mid-way. The slow test above does it for real."""
    ws = tmp_path
    (ws / "studies").mkdir()
    (ws / "studies" / f"{QUICK}.yaml").write_text(
        f"name: {QUICK}\nbase: {{preset: tiny, train: {{epochs: 6}}}}\nseeds: [0]\nbaseline: a\n"
        "rows:\n  a: {loss.euc_weight: 0}\n  b: {loss.euc_weight: 2}\n")
    (ws / "exec.log").touch()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", _uri(ws))
    _create_store(ws)
    env = {"I2PLOC_TEST_LOG": str(ws / "exec.log"), "I2PLOC_TEST_EPOCH_S": "0.5",
           "PYTHONPATH": os.pathsep.join([str(RUNFNS), str(RUNFNS.parents[1])])}
    code = ("import sys\nimport study_runfns\nfrom orchestrator.launch import run_study\n"
            "from orchestrator.study import load_study\n"
            f"r = run_study(load_study({QUICK!r}), workers=2, devices='cpu', run_fn=study_runfns.sleepy_run, "
            "log_report=False)\nsys.exit(0 if r.complete else 1)\n")
    argv = [sys.executable, "-c", code]
    progress = ws / "mlruns" / "checkpoints" / QUICK

    def mid_run(_: View) -> bool:  # sleepy_run writes its epoch count; 6 epochs of 0.5 s each
        return any(int(p.read_text() or 0) >= 2 for p in progress.glob("*/epoch"))

    first = _start(ws, 0, argv, env)
    _wait_for(first, ws, mid_run, phase="mid-run")
    t_kill = _kill(first)
    killed = {r.run_id for r in _view(ws, QUICK).children if r.status == "RUNNING"}
    assert killed
    time.sleep(1.0)
    t_restart = time.time()
    again = _start(ws, 1, argv, env)
    assert again.proc.wait(timeout=PHASE_TIMEOUT_S) == 0, again.tail()

    runs = tracking.find_runs(experiment=QUICK, uri=_uri(ws))  # visible runs only
    children = [r for r in runs if T.ROW in r.tags]
    assert sorted(r.tags[T.CONFIG_HASH] for r in children) == sorted(p.name for p in progress.iterdir())
    assert len(children) == 2 and {r.status for r in children} == {"FINISHED"}
    assert killed <= {r.run_id for r in children}  # resumed inside the same MLflow run
    assert [r.status for r in runs if r.status == "RUNNING"] == []
    parents = [r for r in runs if r.tags.get(T.KIND) == T.LAUNCH_KIND]
    assert [r.status for r in parents] == ["KILLED", "FINISHED"]  # oldest first
    for r in children:
        if r.run_id in killed:
            assert 0 < r.metrics[T.RUN_ACTIVE] < r.end_s - r.start_s - (t_restart - t_kill)


def test_a_kill_right_after_a_run_finished_leaves_no_ghost_beside_it(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """What a SIGKILL leaves when it lands after a run ended FINISHED but before its worker closed
    the dead attempt of the same config (made by an earlier kill before the first checkpoint) and
    logged its working time: the next `study run` closes the attempt and logs the saved time,
    though nothing is left to run (no worker starts)."""
    from orchestrator.launch import run_study
    from orchestrator.study import load_study

    monkeypatch.chdir(tmp_path)
    (tmp_path / "studies").mkdir()
    (tmp_path / "studies" / f"{QUICK}.yaml").write_text(
        f"name: {QUICK}\nbase: {{preset: tiny}}\nseeds: [0]\nbaseline: a\nrows:\n  a: {{loss.euc_weight: 0}}\n")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", _uri(tmp_path))
    study = load_study(QUICK)
    (run,) = study.unique_runs()
    tags = {T.CONFIG_HASH: run.config_hash, T.ROW: run.row, T.SEED: str(run.seed), T.STUDY: QUICK,
            T.KIND: T.TRAIN_KIND}
    dead = tracking.start_run(experiment=QUICK, run_name="a seed=0", tags=tags).run_id  # killed before a checkpoint
    retry = tracking.start_run(experiment=QUICK, run_name="a seed=0", tags=tags)
    retry.terminate(status="FINISHED")  # ... and its retry killed right after this
    clock = tmp_path / "mlruns" / "checkpoints" / QUICK / run.config_hash / "active_s"
    clock.parent.mkdir(parents=True)
    clock.write_text("12.500")  # the worker's last heartbeat saved the working time

    assert run_study(study, workers=1, devices="cpu", log_report=False).executed == 0
    children = [r for r in tracking.find_runs(experiment=QUICK) if T.ROW in r.tags]
    assert [(r.run_id, r.status) for r in children] == [(retry.run_id, "FINISHED")]
    assert children[0].metrics[T.RUN_ACTIVE] == pytest.approx(12.5, abs=0.1)
    gone = tracking.client().get_run(dead)
    assert (gone.info.lifecycle_stage, gone.info.status) == ("deleted", "FAILED")
