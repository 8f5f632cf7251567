"""`i2ploc ui [--port P] [--storage URL] [--study NAME]`: MLflow and optuna-dashboard, on 127.0.0.1.

The MLflow server reads the project's tracking store (MLFLOW_TRACKING_URI or the default SQLite
file); optuna-dashboard reads the tuning storage (the given --storage, the tuning journal of
--study, else the most recently written tuning journal `mlruns/queue/*.tune.journal`), never a
work queue's journal: the queue's trials are bookkeeping, not a search. Both are child processes in their own process groups, stopped on Ctrl-C, SIGTERM
or SIGHUP alike. The ports are checked before anything starts: a taken port is a one-line error
at once, not a server that dies after its start-up.

A `kill -9` of `i2ploc ui` runs none of its own code, and the servers (mlflow's uvicorn and huey
consumers, optuna-dashboard) would live on under pid 1 holding the ports. So a watchdog process
is started first: it holds the read end of a pipe whose write end only this process has, learns
each server's process group over it, and on end-of-file (this process gone, however it ended)
stops those groups: SIGTERM, then SIGKILL after WATCHDOG_GRACE_S.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer

from orchestrator.errors import UserError
from orchestrator.log import stdout_console
from orchestrator.uri import artifact_root, is_remote, tracking_uri

log = logging.getLogger(__name__)
HOST = "127.0.0.1"  # never another interface: the stores hold unpublished results


@dataclass(frozen=True)
class Servers:
    mlflow_url: str | None  # None when MLFLOW_TRACKING_URI already names a server (nothing started)
    dashboard_url: str | None  # None when there is no Optuna storage yet
    tracking_uri: str
    storage: str | None
    processes: tuple[subprocess.Popen[bytes], ...]


def dashboard_storage(*, storage: str | None, study: str | None, queue_dir: Path | None = None) -> str | None:
    """What optuna-dashboard should open (a journal path or an RDB URL); None when nothing exists yet."""
    from orchestrator.storage import (
        DEFAULT_QUEUE_DIR,
        TUNE_JOURNAL_SUFFIX,
        default_journal_path,
        open_storage,
        warn_old_queue,
    )

    if storage:
        qs = open_storage(storage, study=study or "ui", parallel=False, purpose="tune")  # validates the URL
        warn_old_queue(qs)
        return qs.url
    if study:
        path = default_journal_path(study, root=queue_dir, purpose="tune")
        if not path.is_file():
            raise UserError(f"--study {study!r}: no tuning journal {path} yet (run `i2ploc tune run {study}` first)")
        return str(path)
    journals = sorted((queue_dir or DEFAULT_QUEUE_DIR).glob(f"*{TUNE_JOURNAL_SUFFIX}"), key=lambda p: p.stat().st_mtime)
    return str(journals[-1]) if journals else None


def check_port_free(port: int, *, option: str) -> None:
    """UserError unless `port` can be bound on 127.0.0.1 now (what the server would do seconds later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        # As the servers bind (uvicorn sets it too): a port left in TIME_WAIT by a stopped server is
        # free, one that something listens on is not.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((HOST, port))
        except OSError as err:
            raise UserError(f"{option} {port}: {HOST}:{port} is already in use ({err.strerror}); "
                            f"pick another with {option}") from None


def _executable(name: str) -> str:
    beside = Path(sys.executable).parent / name  # the venv's own copy first
    found = str(beside) if beside.is_file() else shutil.which(name)
    if not found:
        raise UserError(f"{name} not found beside {sys.executable} or on PATH (pip install {name})")
    return found


def _artifact_root(uri: str) -> list[str]:
    root = artifact_root(uri)
    if root is not None:
        root.mkdir(parents=True, exist_ok=True)
        return ["--default-artifact-root", root.resolve().as_uri()]
    return []


def _wait_http(url: str, *, proc: subprocess.Popen[bytes], timeout_s: float, name: str) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if proc.poll() is not None:
            raise UserError(f"{name} exited with code {proc.returncode} before answering on {url} "
                            "(is the port taken? try --port)")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status < 500:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.3)
    raise UserError(f"{name} did not answer on {url} within {timeout_s:.0f} s")


WATCHDOG_GRACE_S = 5.0

# The watchdog's program (run with -c: nothing of this project imported, it starts in milliseconds).
_WATCHDOG = r"""
import os, signal, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
groups = [int(line) for line in sys.stdin if line.strip().isdigit()]
grace = float(sys.argv[1])

def alive(group):
    try:
        os.killpg(group, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True

for sig in (signal.SIGTERM, signal.SIGKILL):
    for group in groups:
        try:
            os.killpg(group, sig)
        except (ProcessLookupError, PermissionError):
            pass
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline and any(alive(g) for g in groups):
        time.sleep(0.1)
    groups = [g for g in groups if alive(g)]
    if not groups:
        break
"""


class Watchdog:
    """Stops the registered process groups when this process ends, even by SIGKILL (see the module doc)."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", _WATCHDOG, str(WATCHDOG_GRACE_S)], stdin=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def watch(self, proc: subprocess.Popen[bytes]) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(f"{proc.pid}\n".encode())  # its group id: started with start_new_session
        self.proc.stdin.flush()

    def close(self) -> None:
        """After the servers were stopped: end the watchdog (it finds their groups gone)."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout=2 * WATCHDOG_GRACE_S + 5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)  # the group we created: mlflow's uvicorn workers too
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


@contextlib.contextmanager
def serve(*, port: int = 5000, dashboard_port: int | None = None, storage: str | None = None,
          study: str | None = None, queue_dir: Path | None = None, ready_timeout_s: float = 90.0,
          log_dir: Path | None = None) -> Iterator[Servers]:
    """Start both servers, wait until they answer HTTP, yield their addresses, stop them on exit."""
    uri = tracking_uri()
    if not is_remote(uri):
        check_port_free(port, option="--port")
    target = dashboard_storage(storage=storage, study=study, queue_dir=queue_dir)
    dport = dashboard_port or port + 1
    if target is not None:
        check_port_free(dport, option="--port")
    procs: list[subprocess.Popen[bytes]] = []
    out = (lambda name: open(log_dir / f"{name}.log", "wb")) if log_dir else (lambda name: subprocess.DEVNULL)
    watchdog = Watchdog()  # before any server: none may outlive this process
    try:
        mlflow_url = None
        if not is_remote(uri):
            if (root := artifact_root(uri)) is not None:
                root.parent.mkdir(parents=True, exist_ok=True)
            from orchestrator.tracking import ensure_store

            ensure_store(uri)  # created whole before the server opens it (its own creation is not atomic)
            cmd = [_executable("mlflow"), "server", "--backend-store-uri", uri, *_artifact_root(uri),
                   "--host", HOST, "--port", str(port), "--workers", "1"]
            procs.append(subprocess.Popen(cmd, stdout=out("mlflow"), stderr=subprocess.STDOUT, start_new_session=True))
            watchdog.watch(procs[-1])
            mlflow_url = f"http://{HOST}:{port}"
        dashboard_url = None
        if target is not None:
            cmd = [_executable("optuna-dashboard"), target, "--host", HOST, "--port", str(dport), "--quiet"]
            procs.append(subprocess.Popen(cmd, stdout=out("optuna-dashboard"), stderr=subprocess.STDOUT,
                                          start_new_session=True))
            watchdog.watch(procs[-1])
            dashboard_url = f"http://{HOST}:{dport}"
        i = 0
        if mlflow_url:
            _wait_http(f"{mlflow_url}/health", proc=procs[i], timeout_s=ready_timeout_s, name="mlflow server")
            i += 1
        if dashboard_url:
            _wait_http(f"{dashboard_url}/", proc=procs[i], timeout_s=ready_timeout_s, name="optuna-dashboard")
        yield Servers(mlflow_url=mlflow_url, dashboard_url=dashboard_url, tracking_uri=uri, storage=target,
                      processes=tuple(procs))
    finally:
        for p in procs:
            _stop(p)
        watchdog.close()


def _stop_on_signal(signum: int, frame: object) -> None:
    # SIGTERM / SIGHUP (a closed terminal, `kill`, a service manager) stop the servers as Ctrl-C does;
    # a second signal must not interrupt the servers' shutdown.
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    raise KeyboardInterrupt


def ui(
    port: Annotated[int, typer.Option("--port", min=1, max=65534,
                                      help="MLflow port; optuna-dashboard uses the next one.")] = 5000,
    storage: Annotated[str | None, typer.Option("--storage", help="Optuna storage URL for the dashboard.")] = None,
    study: Annotated[str | None, typer.Option("--study", help="Show this study's journal in the dashboard.")] = None,
) -> None:
    """Start the MLflow UI and optuna-dashboard on 127.0.0.1; Ctrl-C (or SIGTERM / SIGHUP) stops both."""
    from orchestrator.storage import DEFAULT_QUEUE_DIR
    from orchestrator.tracking import ML_VIEW

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _stop_on_signal)
    try:
        with serve(port=port, storage=storage, study=study) as s:
            if s.mlflow_url:
                stdout_console.print(f"MLflow UI:        {s.mlflow_url}   (store {s.tracking_uri})", highlight=False)
                # MLflow 3.18 opens experiments in its GenAI view unless the URL (or the browser's
                # remembered switch) asks for the model-training one.
                stdout_console.print(f"  training view:  {s.mlflow_url}/#/experiments?{ML_VIEW}", highlight=False)
            else:
                stdout_console.print(f"MLflow UI:        {s.tracking_uri}   (MLFLOW_TRACKING_URI: already a server)",
                                     highlight=False)
            if s.dashboard_url:
                stdout_console.print(f"optuna-dashboard: {s.dashboard_url}   (storage {s.storage})", highlight=False)
            else:
                log.warning("optuna-dashboard not started: no tuning storage yet under %s (run `i2ploc tune run "
                            "NAME`, or pass --storage)", DEFAULT_QUEUE_DIR)
            stdout_console.print("Ctrl-C stops both.", highlight=False)
            while all(p.poll() is None for p in s.processes):
                time.sleep(0.5)
            dead = [p.args[0] for p in s.processes if p.poll() is not None]
            raise UserError(f"{', '.join(map(str, dead))} stopped unexpectedly")
    except KeyboardInterrupt:
        stdout_console.print("stopped", highlight=False)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
