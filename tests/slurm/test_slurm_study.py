"""A study on a real Slurm: `i2ploc study submit` of a tiny study (2 rows x 2 seeds x 3 epochs) as a
2-task job array on a single-node slurmctld/slurmd, the queue in PostgreSQL, tracking on a real
`mlflow server` (loopback, its own artifact root, --serve-artifacts) that both tasks reach.

Each task has its own run folder (`--runs-dir` names the task and its restart count), as on nodes
without a shared filesystem: a run that moves has no local checkpoint, so its checkpoint must come
from the MLflow artifact store. While a run trains, its task is preempted (`scontrol requeue`,
then released at once with `scontrol update StartTime=now`) or, in the second case, cancelled
(`scancel`). Afterwards MLflow must show one FINISHED run per config, nothing RUNNING, the
preempted run FINISHED in the same MLflow run after resuming from the stored checkpoint with no
epoch trained twice, and the task logs per-epoch lines. Run with -s to see the preemption's
numbers (run id before and after, epochs trained on each side).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from cli_helpers import ENTRY_POINT, run_i2ploc

from orchestrator import tags as T

pytestmark = [pytest.mark.slurm, pytest.mark.slow, pytest.mark.postgres]

EPOCHS = 3
ROWS = {"a": 0, "b": 1}  # loss.euc_weight per row
SEEDS = (0, 1)
VAL = "val/recall_at_1"  # logged once per epoch step: 0 (untrained) .. EPOCHS
SERVER_START_S = 240
STUDY_TIMEOUT_S = 2400  # the whole array, requeue included (an idle 2-core machine: 3-4 min; a loaded one: 20+)
ACT_TIMEOUT_S = 900  # until a run is mid-training
RUNS_DIR = "runs/task${SLURM_ARRAY_TASK_ID}-r${SLURM_RESTART_COUNT:-0}"  # expanded by each task on its node
_RUN_DIR_TASK = re.compile(r"runs/task(\d+)-r(\d+)/")


# ----------------------------------------------------------------------------- services
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=5) as resp:
            return resp.status == 200
    except OSError:
        return False


@pytest.fixture(scope="module")
def tracking_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """`mlflow server` on 127.0.0.1 with its own SQLite backend and proxied artifact root."""
    base = tmp_path_factory.mktemp("mlflow-server")
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    mlflow = Path(sys.executable).with_name("mlflow")
    exe = str(mlflow) if mlflow.exists() else shutil.which("mlflow")
    assert exe, "the mlflow command is not installed next to this Python"
    log = base / "server.log"
    with log.open("wb") as out:
        proc = subprocess.Popen([exe, "server", "--backend-store-uri", f"sqlite:///{base / 'mlflow.db'}",
                                 "--artifacts-destination", str(base / "artifacts"), "--serve-artifacts",
                                 "--host", "127.0.0.1", "--port", str(port), "--workers", "4"],
                                cwd=base, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + SERVER_START_S
        while not _answers(f"{url}/health"):
            assert proc.poll() is None, f"mlflow server exited:\n{log.read_text()[-3000:]}"
            assert time.monotonic() < deadline, f"mlflow server not up in {SERVER_START_S} s:\n{log.read_text()[-3000:]}"
            time.sleep(1)
        yield url
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`i2ploc data synth` at small sizes: one training world of 80 frames (epochs of seconds, long
    enough to stop a run inside one), one validation and one test world of 12 frames."""
    out = tmp_path_factory.mktemp("slurm-data") / "synth"
    done = subprocess.run([str(ENTRY_POINT), "data", "synth", "--out", str(out), "--sequences", "3",
                           "--eval-sequences", "1", "--frames", "80", "--eval-frames", "12", "--workers", "1", "-q"],
                          capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    return out


# ----------------------------------------------------------------------------- Slurm and MLflow
def _slurm(*argv: str, env: dict[str, str], check: bool = True) -> str:
    proc = subprocess.run(list(argv), capture_output=True, text=True, env={**os.environ, **env}, timeout=60)
    assert proc.returncode == 0 or not check, f"{' '.join(argv)}: {proc.stderr}"
    return proc.stdout.strip()


def _state(job: str, env: dict[str, str]) -> str:
    """squeue's state of a job or array task; '' once it left the queue (squeue never needs sacct)."""
    return _slurm("squeue", "-h", "-j", job, "-o", "%T", env=env, check=False).replace("\n", " ")


def _client(url: str):  # an MlflowClient; mlflow is imported late (slow to import)
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=url)


@dataclass
class Study:
    name: str
    ws: Path
    job: str
    url: str
    slurm_env: dict[str, str]

    def runs(self) -> list:
        client = _client(self.url)
        exp = client.get_experiment_by_name(self.name)
        return [] if exp is None else client.search_runs([exp.experiment_id], max_results=1000)

    def children(self) -> list:
        return [r for r in self.runs() if T.ROW in r.data.tags]

    def val_steps(self, run_id: str) -> list[tuple[int, int]]:
        """(epoch step, timestamp ms) of every validation value logged, in logging order."""
        hist = _client(self.url).get_metric_history(run_id, VAL)
        return sorted(((m.step, m.timestamp) for m in hist), key=lambda x: (x[1], x[0]))

    def logs(self) -> dict[str, str]:
        return {p.name: p.read_text(errors="replace") for p in sorted((self.ws / "mlruns" / "slurm").glob("*.log"))}

    def tail(self) -> str:
        return "\n".join(f"--- {k}\n{v[-2500:]}" for k, v in self.logs().items())


def _submit(ws: Path, name: str, *, postgres_url: str, url: str, slurm_env: dict[str, str]) -> Study:
    res = run_i2ploc("study", "submit", name, "--storage", postgres_url, "--workers", "2",
                     "--cpus-per-worker", "1", "--runs-dir", f"{ws}/{RUNS_DIR}", cwd=ws,
                     env={"MLFLOW_TRACKING_URI": url, **slurm_env})
    assert res.code == 0, res.stderr
    m = re.search(r"submitted Slurm job (\d+)", res.stdout)
    assert m, res.stdout
    assert f"squeue -j {m.group(1)}" in res.stdout and f"scancel {m.group(1)}" in res.stdout
    return Study(name=name, ws=ws, job=m.group(1), url=url, slurm_env=slurm_env)


def _workspace(tmp_path: Path, synth: Path, name: str) -> Path:
    (tmp_path / "studies").mkdir()
    rows = "".join(f"  {row}: {{loss.euc_weight: {w}}}\n" for row, w in ROWS.items())
    (tmp_path / "studies" / f"{name}.yaml").write_text(
        f"name: {name}\n"
        f"base: {{preset: tiny, data: {{path: '{synth}', workers: 0, num_points: 256}}, "
        f"train: {{epochs: {EPOCHS}, batch_size: 2}}, eval: {{diagnostics: false}}}}\n"
        f"seeds: {list(SEEDS)}\nbaseline: a\nrows:\n" + rows)
    return tmp_path


def _mid_training(study: Study) -> tuple[str, int]:
    """A child run that is RUNNING with at least one epoch trained and one left, and the array task
    training it (its run folder names the task)."""
    deadline = time.monotonic() + ACT_TIMEOUT_S
    while time.monotonic() < deadline:
        for r in study.children():
            if r.info.status != "RUNNING":
                continue
            steps = {s for s, _ in study.val_steps(r.info.run_id)}
            m = _RUN_DIR_TASK.search(r.data.tags.get(T.RUN_DIR, ""))
            if m and 1 in steps and EPOCHS - 1 not in steps:
                return r.info.run_id, int(m.group(1))
        assert _state(study.job, study.slurm_env), f"job {study.job} ended before a run trained:\n{study.tail()}"
        time.sleep(1)  # the server also answers the tasks: do not crowd it
    pytest.fail(f"no run mid-training within {ACT_TIMEOUT_S} s:\n{study.tail()}")


def _wait_preempted(study: Study, run_id: str) -> dict[str, str]:
    """The run's tags once its worker checkpointed and released it (tagged preempted, not RUNNING)."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        run = _client(study.url).get_run(run_id)
        if run.info.status != "RUNNING" and T.PREEMPTED in run.data.tags:
            assert run.info.status == "KILLED", run.info.status  # resumable: neither FINISHED nor FAILED
            return dict(run.data.tags)
        time.sleep(0.5)
    pytest.fail(f"run {run_id} was not marked preempted within 120 s:\n{study.tail()}")


def _restarts(task: str, env: dict[str, str]) -> int:
    m = re.search(r"\bRestarts=(\d+)", _slurm("scontrol", "-o", "show", "job", task, env=env, check=False))
    return int(m.group(1)) if m else 0


def _release_requeued(study: Study, task: str) -> None:
    """Once the task is requeued (its restart count goes up), release it: a requeued task waits
    ~150 s (its BeginTime) before it may run again."""
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        state = _state(task, study.slurm_env)
        if _restarts(task, study.slurm_env) >= 1:
            if state == "RUNNING":
                return
            if state == "PENDING":
                _slurm("scontrol", "update", f"JobId={task}", "StartTime=now", env=study.slurm_env, check=False)
        time.sleep(1)
    pytest.fail(f"task {task} was not requeued and run again within 180 s (state {_state(task, study.slurm_env)!r}, "
                f"restarts {_restarts(task, study.slurm_env)}):\n{study.tail()}")


def _wait_done(study: Study) -> None:
    deadline = time.monotonic() + STUDY_TIMEOUT_S
    while _state(study.job, study.slurm_env):
        if time.monotonic() > deadline:
            _slurm("scancel", study.job, env=study.slurm_env, check=False)
            pytest.fail(f"job {study.job} still in the queue after {STUDY_TIMEOUT_S} s:\n{study.tail()}")
        time.sleep(2)


def _check_outcome(study: Study, *, preempted: str, before: dict[str, str], case: str, task: int) -> None:
    runs = study.runs()
    assert not [r.info.run_id for r in runs if r.info.status == "RUNNING"], f"RUNNING runs left:\n{study.tail()}"
    children = [r for r in runs if T.ROW in r.data.tags]
    finished: dict[str, list[str]] = {}
    for r in children:
        if r.info.status == "FINISHED":
            finished.setdefault(r.data.tags[T.CONFIG_HASH], []).append(r.info.run_id)
    assert len(finished) == len(ROWS) * len(SEEDS), (finished, study.tail())
    assert all(len(ids) == 1 for ids in finished.values()), finished  # one FINISHED run per config

    # the preempted run finished in the same MLflow run, each epoch step logged once
    h = before[T.CONFIG_HASH]
    assert finished[h] == [preempted], (finished[h], preempted)
    after = _client(study.url).get_run(preempted)
    assert after.data.tags.get(T.PREEMPTED) == "1", after.data.tags
    logged = study.val_steps(preempted)
    assert sorted(s for s, _ in logged) == list(range(EPOCHS + 1)), logged  # no epoch trained (logged) twice
    stopped_at = int(re.search(r"epoch=(\d+)", before[T.LAST_CHECKPOINT]).group(1))
    assert 1 <= stopped_at < EPOCHS, before[T.LAST_CHECKPOINT]
    # its checkpoint came from the artifact store: it resumed in another task's or another restart's
    # run folder, made after the stop (so it never held the checkpoint), and went on from the epoch
    # after the stop. (The run_dir tag keeps naming the first folder.)
    dir_before = before[T.RUN_DIR]
    folders = {p.relative_to(study.ws).as_posix(): p for p in (study.ws / "runs").glob(f"*/{study.name}/{h}")}
    assert dir_before in folders and len(folders) == 2, (dir_before, sorted(folders))
    [dir_after] = [f for f in folders if f != dir_before]
    assert (folders[dir_after] / "best.pt").is_file(), sorted(p.name for p in folders[dir_after].iterdir())
    # the task logs are readable progress: per-epoch lines from every task; the preempted run's
    # epochs each appear once, those after the stop in the log of the task that resumed it
    logs = study.logs()
    assert len(logs) == 2, list(logs)
    for k, text in logs.items():
        assert re.search(rf"epoch [1-{EPOCHS}]/{EPOCHS}", text), (k, text[-2000:])
    epoch_line = re.compile(rf"\({h}\) epoch (\d+)/{EPOCHS}")
    printed = sorted(int(e) for text in logs.values() for e in epoch_line.findall(text))
    assert printed == list(range(1, EPOCHS + 1)), (printed, study.tail())
    resumed_in = [k for k, text in logs.items()
                  if any(int(e) > stopped_at for e in epoch_line.findall(text.split(f"{h}): preempted")[-1]))]
    assert resumed_in, study.tail()
    first_after = min(t for s, t in logged if s > stopped_at)
    last_before = max(t for s, t in logged if s <= stopped_at)
    assert last_before < first_after
    print(f"\n[slurm {case}] job {study.job} task {task}: MLflow run {preempted} (config {h}) stopped after "
          f"epoch {stopped_at}/{EPOCHS} in {dir_before}; trained epochs 1-{stopped_at} before, "
          f"{stopped_at + 1}-{EPOCHS} after; finished in MLflow run {finished[h][0]} "
          f"(status {after.info.status}) in {dir_after}; resumed from the artifact store ({', '.join(resumed_in)})")


# ----------------------------------------------------------------------------- the two cases
def test_requeued_task_resumes_its_run_from_the_artifact_store(
        tmp_path: Path, synth: Path, postgres_url: str, tracking_server: str, slurm_env: dict[str, str]) -> None:
    name = f"slurm-requeue-{uuid.uuid4().hex[:6]}"
    study = _submit(_workspace(tmp_path, synth, name), name, postgres_url=postgres_url, url=tracking_server,
                    slurm_env=slurm_env)
    run_id, task = _mid_training(study)
    task_id = f"{study.job}_{task}"
    _slurm("scontrol", "requeue", task_id, env=slurm_env)
    before = _wait_preempted(study, run_id)
    _release_requeued(study, task_id)
    _wait_done(study)
    _check_outcome(study, preempted=run_id, before=before, case="scontrol requeue", task=task)
    log = study.logs()[f"{name}-{study.job}_{task}.log"]
    assert "(restart 0)" in log and "(restart 1)" in log, log[-3000:]  # one log, both lives (append)


def test_cancelled_task_hands_its_run_to_the_other_task(
        tmp_path: Path, synth: Path, postgres_url: str, tracking_server: str, slurm_env: dict[str, str]) -> None:
    name = f"slurm-scancel-{uuid.uuid4().hex[:6]}"
    study = _submit(_workspace(tmp_path, synth, name), name, postgres_url=postgres_url, url=tracking_server,
                    slurm_env=slurm_env)
    run_id, task = _mid_training(study)
    _slurm("scancel", f"{study.job}_{task}", env=slurm_env)
    before = _wait_preempted(study, run_id)
    _wait_done(study)
    _check_outcome(study, preempted=run_id, before=before, case="scancel", task=task)
    cancelled = study.logs()[f"{name}-{study.job}_{task}.log"]
    assert "(restart 1)" not in cancelled, cancelled[-3000:]  # scancel is final: the other task took the run


def test_time_limit_warning_makes_the_task_requeue_itself(
        tmp_path: Path, synth: Path, postgres_url: str, tracking_server: str, slurm_env: dict[str, str]) -> None:
    """The signal `--signal=B:USR1@120` sends before the time limit, sent now to the batch shell (the
    exec'd launcher): the run checkpoints and the launcher requeues its own task (slurm.requeue_self)."""
    name = f"slurm-usr1-{uuid.uuid4().hex[:6]}"
    study = _submit(_workspace(tmp_path, synth, name), name, postgres_url=postgres_url, url=tracking_server,
                    slurm_env=slurm_env)
    run_id, task = _mid_training(study)
    task_id = f"{study.job}_{task}"
    _slurm("scancel", "--batch", "--signal=USR1", task_id, env=slurm_env)
    before = _wait_preempted(study, run_id)
    _release_requeued(study, task_id)  # nobody but the task itself requeued it
    _wait_done(study)
    _check_outcome(study, preempted=run_id, before=before, case="time-limit warning (USR1)", task=task)
    log = study.logs()[f"{name}-{study.job}_{task}.log"]
    assert "(restart 0)" in log and "(restart 1)" in log, log[-3000:]
