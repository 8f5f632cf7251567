"""`i2ploc ui`: a real mlflow server and a real optuna-dashboard on 127.0.0.1, then stopped."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import optuna
import pytest

from orchestrator.cli import ui as ui_cli
from orchestrator.errors import UserError
from orchestrator.storage import open_storage


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str) -> tuple[int, str]:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.status, r.read().decode(errors="replace")


@pytest.fixture
def project(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    qs = open_storage(None, study="uistudy", purpose="tune")  # mlruns/queue/uistudy.tune.journal, as `tune` makes it
    optuna.create_study(study_name="tune:uistudy:row", storage=qs.storage, direction="maximize")
    return tmp_path


def test_dashboard_storage_choice(project: Path) -> None:
    assert ui_cli.dashboard_storage(storage=None, study=None) == str(Path("mlruns/queue/uistudy.tune.journal"))
    assert ui_cli.dashboard_storage(storage=None, study="uistudy").endswith("uistudy.tune.journal")
    # a newer work-queue journal is never what the dashboard opens
    open_storage(None, study="later")
    assert ui_cli.dashboard_storage(storage=None, study=None) == str(Path("mlruns/queue/uistudy.tune.journal"))
    with pytest.raises(UserError, match="no tuning journal"):
        ui_cli.dashboard_storage(storage=None, study="nope")
    with pytest.raises(UserError, match="unsupported scheme"):
        ui_cli.dashboard_storage(storage="mysql://x/y", study=None)


@pytest.mark.slow
def test_serve_starts_both_on_loopback_and_stops_them(project: Path) -> None:
    port, dport = _free_port(), _free_port()
    with ui_cli.serve(port=port, dashboard_port=dport, log_dir=project) as s:
        assert s.mlflow_url == f"http://127.0.0.1:{port}" and s.dashboard_url == f"http://127.0.0.1:{dport}"
        status, _ = _get(f"{s.mlflow_url}/health")
        assert status == 200
        status, body = _get(f"{s.mlflow_url}/api/2.0/mlflow/experiments/search?max_results=10")
        assert status == 200 and "Default" in body  # it reads the project's store
        status, body = _get(f"{s.dashboard_url}/api/studies")
        assert status == 200 and "tune:uistudy:row" in body  # it reads the study storage
        procs = s.processes
        # bound to loopback only: the machine's other address does not answer
        other = socket.gethostbyname(socket.gethostname())
        if not other.startswith("127."):
            with pytest.raises(OSError):
                socket.create_connection((other, port), timeout=2).close()
    assert all(p.poll() is not None for p in procs)


@pytest.mark.slow
def test_cli_ui_prints_addresses_and_ctrl_c_stops(project: Path) -> None:
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli.main", "ui", "--port", str(port)],
                            cwd=project, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True, text=True)
    lines: list[str] = []
    try:
        t0 = time.time()
        assert proc.stdout is not None
        while time.time() - t0 < 180:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "Ctrl-C" in line:
                break
        out = "".join(lines)
        assert f"http://127.0.0.1:{port}" in out and f"http://127.0.0.1:{port + 1}" in out, out
        assert _get(f"http://127.0.0.1:{port + 1}/api/studies")[0] == 200
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal sends to the group
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    for p in (port, port + 1):
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", p), timeout=2).close()


def _entry_point() -> str:
    return str(Path(sys.executable).parent / "i2ploc")


@pytest.mark.parametrize("taken", ["mlflow", "dashboard"])
def test_taken_port_is_one_line_before_anything_starts(project: Path, taken: str) -> None:
    port = _free_port()
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", port if taken == "mlflow" else port + 1))
        blocker.listen()
        before = sorted(p.name for p in (project / "mlruns").rglob("*"))
        proc = subprocess.run([_entry_point(), "ui", "--port", str(port)], cwd=project, capture_output=True,
                              text=True, timeout=60, env={**os.environ})
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    busy = port if taken == "mlflow" else port + 1
    assert len(lines) == 1 and f"127.0.0.1:{busy} is already in use" in lines[0] and "--port" in lines[0]
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert sorted(p.name for p in (project / "mlruns").rglob("*")) == before  # nothing started, nothing written


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "remote"), [(signal.SIGTERM, False), (signal.SIGHUP, False), (signal.SIGTERM, True)])
def test_cli_ui_stops_its_servers_on_sigterm_and_sighup(project: Path, sig: signal.Signals, remote: bool) -> None:
    # remote: MLFLOW_TRACKING_URI names a server already, so only optuna-dashboard is started (quicker)
    port = _free_port()
    env = {**os.environ, **({"MLFLOW_TRACKING_URI": f"http://127.0.0.1:{_free_port()}"} if remote else {})}
    proc = subprocess.Popen([_entry_point(), "ui", "--port", str(port)], cwd=project, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True, text=True)
    try:
        assert proc.stdout is not None
        t0, out = time.time(), ""
        while time.time() - t0 < 180 and "Ctrl-C" not in out:
            line = proc.stdout.readline()
            if not line:
                break
            out += line
        assert f"http://127.0.0.1:{port + 1}" in out, out
        proc.send_signal(sig)  # to the ui process only, as `kill PID` or a closed terminal does
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    for p in (port + 1,) if remote else (port, port + 1):  # children gone: nothing answers, the ports are free
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", p), timeout=2).close()
        with socket.socket() as s:  # as a server binds it (SO_REUSEADDR: TIME_WAIT left by our requests is fine)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", p))


def _descendants(pid: int) -> list[int]:
    import psutil

    return [p.pid for p in psutil.Process(pid).children(recursive=True)]


def _running(pids: list[int]) -> list[int]:
    """The pids that are still running processes (a zombie waiting for pid 1 to reap it holds nothing)."""
    import psutil

    out = []
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                out.append(pid)
        except psutil.NoSuchProcess:
            pass
    return out


@pytest.mark.slow
def test_kill_9_of_ui_takes_every_server_process_with_it(project: Path) -> None:
    """SIGKILL runs none of the ui's own code: the watchdog stops mlflow (uvicorn, huey consumers) and
    optuna-dashboard within seconds, and both ports are free again (issue 22 item 9)."""
    port = _free_port()
    proc = subprocess.Popen([_entry_point(), "ui", "--port", str(port)], cwd=project, env={**os.environ},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True, text=True)
    servers: list[int] = []
    try:
        assert proc.stdout is not None
        t0, out = time.time(), ""
        while time.time() - t0 < 180 and "Ctrl-C" not in out:
            line = proc.stdout.readline()
            if not line:
                break
            out += line
        assert f"http://127.0.0.1:{port}" in out and f"http://127.0.0.1:{port + 1}" in out, out
        assert _get(f"http://127.0.0.1:{port}/health")[0] == 200
        time.sleep(2)  # mlflow's huey consumers start after the server answers
        servers = [p for p in _descendants(proc.pid)]
        assert len(servers) >= 3, servers  # watchdog, mlflow server (+ its workers), optuna-dashboard
        proc.kill()  # SIGKILL to the ui process alone, as `kill -9 PID` does
        proc.wait(timeout=10)
        t_kill = time.monotonic()
        while _running(servers) and time.monotonic() - t_kill < 15:
            time.sleep(0.2)
        gone_s = time.monotonic() - t_kill
        assert not _running(servers), f"still running {gone_s:.1f} s after the kill: {_running(servers)}"
    finally:
        for pid in _running(servers):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    for p in (port, port + 1):
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", p), timeout=2).close()
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", p))
