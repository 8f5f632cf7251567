"""`i2ploc study submit` through the installed entry point: the sbatch script it prints (every
line a cluster needs, valid bash), its refusals (one line, exit 2, nothing written), and what
orchestrator.slurm tells a worker running under Slurm. The `slurm`-marked tests use a real
slurmctld/slurmd (tests/slurm/conftest.py)."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import ENTRY_POINT, assert_one_error_line, make_prepared, run_i2ploc

from orchestrator import slurm

NAME = "subm"
PG = "postgresql://u@db-host/i2ploc"


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_prepared(tmp_path_factory.mktemp("submit-data") / "tiny", frames=4)


@pytest.fixture
def ws(tmp_path: Path, data: Path) -> Path:
    (tmp_path / "studies").mkdir()
    (tmp_path / "studies" / f"{NAME}.yaml").write_text(
        f"name: {NAME}\nbase: {{preset: tiny, data: {{path: '{data}'}}, train: {{epochs: 1}}}}\n"
        "seeds: [0]\nbaseline: a\nrows:\n  a: {}\n  b: {loss.euc_weight: 0}\n")
    return tmp_path


def _directives(script: str) -> list[str]:
    return [ln.split("#", 2)[1].split(None, 1)[1].strip() for ln in script.splitlines() if ln.startswith("#SBATCH ")]


def test_dry_run_prints_a_complete_sbatch_script(ws: Path) -> None:
    res = run_i2ploc("study", "submit", NAME, "--storage", PG, "--workers", "3", "--max-parallel", "2",
                     "--partition", "gpu", "--gpus-per-worker", "1", "--cpus-per-worker", "4", "--time", "02:00:00",
                     "--sbatch-arg=--mem=16G", "--set", "train.epochs=2", "--runs-dir", "$TMPDIR/i2ploc runs",
                     "--checkpoint-every", "10", "--dry-run", cwd=ws,
                     env={"MLFLOW_TRACKING_URI": "http://tracking-host:5000"})
    assert res.code == 0, res.stderr
    script = res.stdout
    assert script.startswith("#!/bin/bash\n")
    directives = [d.split("  ")[0] for d in _directives(script)]
    for want in ("--job-name=i2ploc-subm", "--array=0-2%2", f"--chdir={ws}",
                 f"--output={ws}/mlruns/slurm/{NAME}-%A_%a.log", "--open-mode=append", "--requeue",
                 "--signal=B:USR1@120", "--partition=gpu", "--gres=gpu:1", "--cpus-per-task=4",
                 "--time=02:00:00", "--mem=16G"):
        assert want in directives, (want, directives)
    assert directives.index("--mem=16G") == len(directives) - 1  # the user's own options come last: they win
    lines = script.splitlines()
    assert "set -euo pipefail" in lines
    assert "export MLFLOW_TRACKING_URI=http://tracking-host:5000" in lines
    [exec_line] = [ln for ln in lines if ln.startswith("exec ")]
    assert exec_line == (f"exec {ENTRY_POINT} study work {NAME} --storage {PG} --workers 1 --set train.epochs=2 "
                         '--checkpoint-every 10 --runs-dir "$TMPDIR/i2ploc runs"')
    assert Path(exec_line.split()[1]).is_absolute()
    assert any("SLURM_ARRAY_TASK_ID" in ln and ln.startswith("echo ") for ln in lines)  # each task says who it is
    assert sum(ln.startswith("#") and not ln.startswith(("#!", "#SBATCH")) for ln in lines) >= 5  # comments
    # valid bash, and every #SBATCH line comes before the first command (sbatch stops reading there)
    path = ws / "printed.sbatch"
    path.write_text(script)
    assert subprocess.run(["bash", "-n", str(path)], capture_output=True).returncode == 0
    first_cmd = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    assert max(i for i, ln in enumerate(lines) if ln.startswith("#SBATCH")) < first_cmd
    assert "nothing submitted" in res.stderr
    assert not (ws / "mlruns").exists()  # a dry run writes nothing


def test_dry_run_of_a_local_tracking_store_warns_and_uses_its_absolute_path(ws: Path) -> None:
    res = run_i2ploc("study", "submit", NAME, "--storage", PG, "--dry-run", cwd=ws,
                     env={"MLFLOW_TRACKING_URI": "sqlite:///mlruns/mlflow.db"})
    assert res.code == 0, res.stderr
    assert f"export MLFLOW_TRACKING_URI=sqlite:///{ws}/mlruns/mlflow.db" in res.stdout.splitlines()
    assert "--array=0-0 " in res.stdout and "%" not in res.stdout.split("--array=")[1].split()[0]
    assert re.search(r"WARNING .*local store .*mlflow server", res.stderr.replace("\n", " ")), res.stderr


REFUSALS = [
    ([], "needs --storage postgresql://"),
    (["--storage", "mlruns/queue/x.journal"], "a journal file is local to one machine"),
    (["--storage", "sqlite:///q.db"], "SQLite cannot be shared"),
    (["--storage", "mysql://u@h/db"], "unsupported scheme 'mysql'"),
    (["--storage", "postgresql://hostonly"], "expected postgresql://user[:password]@host[:port]/database"),
    (["--storage", PG, "--time", "1:2:3:4"], "--time '1:2:3:4': expected HH:MM:SS"),
    (["--storage", PG, "--time", "00:01:00"], "not longer than the warning signal's 120 s"),
    (["--storage", PG, "--sbatch-arg", "mem=16G"], "--sbatch-arg 'mem=16G': expected one sbatch option"),
    (["--storage", PG, "--set", "train.epoch=3"], "'train.epoch'"),
]


@pytest.mark.parametrize(("argv", "needle"), REFUSALS, ids=[" ".join(a) or "no-storage" for a, _ in REFUSALS])
def test_refusals_are_one_line_exit_2_and_write_nothing(ws: Path, argv: list[str], needle: str) -> None:
    res = run_i2ploc("study", "submit", NAME, *argv, cwd=ws)
    assert_one_error_line(res, code=2, needle=needle)
    assert res.stdout == "" and not (ws / "mlruns").exists()


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed again when the socket goes


def test_an_unreachable_queue_fails_at_submit_not_in_every_task(ws: Path) -> None:
    res = run_i2ploc("study", "submit", NAME, "--storage", f"postgresql://u@127.0.0.1:{_closed_port()}/db", cwd=ws)
    assert_one_error_line(res, code=2, needle="cannot connect")
    assert not (ws / "mlruns").exists()


@pytest.mark.postgres
def test_without_sbatch_submit_says_so(ws: Path, tmp_path: Path, postgres_url: str) -> None:
    empty = tmp_path / "bin"
    empty.mkdir()
    res = run_i2ploc("study", "submit", NAME, "--storage", postgres_url, cwd=ws, env={"PATH": str(empty)})
    assert_one_error_line(res, code=2, needle="sbatch not found")
    assert not (ws / "mlruns").exists()


# ----------------------------------------------------------------------------- inside a task
def test_job_id_and_gpus_read_slurms_environment() -> None:
    array = {"SLURM_JOB_ID": "107", "SLURM_ARRAY_JOB_ID": "100", "SLURM_ARRAY_TASK_ID": "7"}
    assert slurm.job_id(array) == "100_7"
    assert slurm.job_id({"SLURM_JOB_ID": "42"}) == "42"
    assert slurm.job_id({}) is None
    assert slurm.allocated_gpus({**array, "SLURM_STEP_GPUS": "2,3", "SLURM_JOB_GPUS": "0,1,2,3"}) == ["2", "3"]
    assert slurm.allocated_gpus({**array, "SLURM_JOB_GPUS": "1"}) == ["1"]
    assert slurm.allocated_gpus(array) is None  # a CPU job
    assert slurm.allocated_gpus({"SLURM_JOB_GPUS": "0"}) is None  # not a Slurm job: a stray variable


def test_requeue_outside_slurm_is_false_and_quiet(caplog: pytest.LogCaptureFixture) -> None:
    assert slurm.requeue_self({}) is False
    caplog.clear()  # its INFO line, when an earlier test left the root logger at INFO
    env = {"SLURM_JOB_ID": "1", "PATH": "/nonexistent"}
    old = os.environ["PATH"]
    os.environ["PATH"] = "/nonexistent"  # scontrol cannot be found: False, one warning, no exception
    try:
        with caplog.at_level("WARNING", logger="orchestrator.slurm"):
            assert slurm.requeue_self(env) is False
    finally:
        os.environ["PATH"] = old
    assert len([r for r in caplog.records if r.name == "orchestrator.slurm"]) == 1


@pytest.mark.parametrize(("text", "seconds"), [("30", 1800), ("05:30", 330), ("02:00:00", 7200),
                                               ("1-00", 86400), ("1-02:03:04", 93784), ("x", None), ("1:2:3:4", None)])
def test_time_limit_forms_of_sbatch(text: str, seconds: int | None) -> None:
    assert slurm.time_limit_s(text) == seconds


# ----------------------------------------------------------------------------- on a real Slurm
def _squeue_state(job: str, env: dict[str, str]) -> str:
    out = subprocess.run(["squeue", "-h", "-j", job, "-o", "%T"], capture_output=True, text=True,
                         env={**os.environ, **env})
    return out.stdout.strip()


@pytest.mark.slurm
def test_requeue_self_puts_a_running_job_back_in_the_queue(slurm_env: dict[str, str], tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    script = tmp_path / "sleep.sbatch"
    script.write_text(f"#!/bin/bash\n#SBATCH --requeue\n#SBATCH --output={tmp_path}/%j.log\nsleep 300\n")
    env = {**os.environ, **slurm_env}
    job = subprocess.run(["sbatch", "--parsable", str(script)], capture_output=True, text=True, env=env,
                         check=True).stdout.strip().split(";")[0]
    try:
        deadline = time.monotonic() + 120
        while _squeue_state(job, slurm_env) != "RUNNING":
            assert time.monotonic() < deadline, f"job {job} never ran: {_squeue_state(job, slurm_env)!r}"
            time.sleep(0.5)
        monkeypatch.setenv("SLURM_CONF", slurm_env["SLURM_CONF"])
        assert slurm.requeue_self({"SLURM_JOB_ID": job}) is True
        show = subprocess.run(["scontrol", "show", "job", job], capture_output=True, text=True, env=env).stdout
        assert "Restarts=1" in show, show
        assert slurm.requeue_self({"SLURM_JOB_ID": "999999"}) is False  # no such job: False, no exception
    finally:
        subprocess.run(["scancel", job], env=env, capture_output=True)
