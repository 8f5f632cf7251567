"""The tracking store as a user meets it, through the installed `i2ploc` (issue 22, items 1-4).

A URI no store can open, a server that does not answer, a store half-created by a kill: one line,
exit 2, before any work. Reads never create a store. A kill -9 while a store is being created
leaves either no store or a whole one.
"""

from __future__ import annotations

import os
import signal
import socket
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import ENTRY_POINT, assert_one_error_line, run_i2ploc

STUDY = """\
name: st
seeds: [0]
base:
  data: {{path: {data}}}
  train: {{epochs: 1, batch_size: 2}}
rows:
  a: {{}}
"""


def _study(project: Path, data: Path) -> None:
    (project / "studies").mkdir(exist_ok=True)
    (project / "studies" / "st.yaml").write_text(STUDY.format(data=data))


def _closed_port() -> int:
    with socket.socket() as s:  # bound then closed: nothing listens there
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------ item 3: URIs no store opens
@pytest.mark.parametrize(("uri", "needle"), [
    ("gopher://x/y", "unsupported scheme 'gopher'"),
    ("mlruns", "not a URL"),
    ("sqlite:///{proj}", "is a folder, not a database file"),
    ("sqlite:///{proj}/afile/mlflow.db", "is a file, so"),
], ids=["gopher", "bare-path", "sqlite-folder", "sqlite-under-a-file"])
@pytest.mark.parametrize("argv", [("study", "plan", "st"), ("report", "st"), ("train", "--data", "{data}")],
                         ids=["plan", "report", "train"])
def test_unusable_tracking_uri_is_one_line_before_any_work(uri: str, needle: str, argv: tuple[str, ...],
                                                           project: Path, prepared: Path) -> None:
    _study(project, prepared)
    (project / "afile").write_text("x")
    before = sorted(p.name for p in project.rglob("*"))
    env = {"MLFLOW_TRACKING_URI": uri.replace("{proj}", str(project))}
    t0 = time.monotonic()
    res = run_i2ploc(*[a.replace("{data}", str(prepared)) for a in argv], cwd=project, env=env, timeout=60)
    assert_one_error_line(res, code=2, needle=needle)
    assert time.monotonic() - t0 < 15
    assert sorted(p.name for p in project.rglob("*")) == before  # nothing written


# ------------------------------------------------------------------ item 2: a server that does not answer
@pytest.mark.parametrize("argv", [("study", "plan", "st"), ("report", "st")], ids=["plan", "report"])
def test_unreachable_tracking_server_is_one_line_within_15_s(argv: tuple[str, ...], project: Path,
                                                             prepared: Path) -> None:
    _study(project, prepared)
    t0 = time.monotonic()
    res = run_i2ploc(*argv, cwd=project, env={"MLFLOW_TRACKING_URI": f"http://127.0.0.1:{_closed_port()}"},
                     timeout=60)
    elapsed = time.monotonic() - t0
    assert_one_error_line(res, code=2, needle="does not answer")
    assert elapsed < 15, elapsed
    assert not (project / "mlruns").exists()


# ------------------------------------------------------------------ item 4: reads never write
@pytest.mark.slow  # imports torch in the CLI process (the runner)
@pytest.mark.parametrize("argv", [("train", "--resume", "0123456789abcdef0123456789abcdef"),
                                  ("eval", "--run-id", "deadbeef")], ids=["train-resume", "eval-run-id"])
def test_reading_an_unknown_run_creates_no_store(argv: tuple[str, ...], project: Path) -> None:
    res = run_i2ploc(*argv, cwd=project)
    assert_one_error_line(res, code=2, needle="no such run")
    assert not (project / "mlruns" / "mlflow.db").exists()
    assert not any(project.rglob("*.db")), list(project.rglob("*"))


# ------------------------------------------------------------------ item 1: half-created stores
def _half_created(db: Path, *, tmp_table: bool, runs: int = 0) -> str:
    """A store as a kill during MLflow's own creation leaves it: the initial tables, the migrations
    applied up to some revision in the middle (real MLflow + alembic), optionally alembic's
    temporary table of the migration that was running."""
    code = f"""
import sqlalchemy
from alembic import command
from alembic.script import ScriptDirectory
from mlflow.store.db.utils import InitialBase, _get_alembic_config

url = "sqlite:///{db}"
engine = sqlalchemy.create_engine(url)
InitialBase.metadata.create_all(engine)
config = _get_alembic_config(url)
revisions = list(ScriptDirectory.from_config(config).walk_revisions())[::-1]  # oldest first
middle = revisions[len(revisions) // 2].revision
with engine.begin() as connection:
    config.attributes["connection"] = connection
    command.upgrade(config, middle)
with engine.begin() as connection:
    if {tmp_table}:
        connection.execute(sqlalchemy.text("CREATE TABLE _alembic_tmp_experiment_tags (x INTEGER)"))
    for i in range({runs}):
        connection.execute(sqlalchemy.text(
            "INSERT INTO runs (run_uuid, experiment_id, lifecycle_stage, status) VALUES (:r, 0, 'active', 'FINISHED')"),
            {{"r": f"run{{i}}"}})
print(middle)
"""
    db.parent.mkdir(parents=True, exist_ok=True)
    out = subprocess.run([str(ENTRY_POINT.parent / "python"), "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    return out.stdout.strip().splitlines()[-1]


@pytest.mark.parametrize("tmp_table", [True, False], ids=["alembic-tmp-table", "stopped-between-migrations"])
def test_half_created_store_is_one_line_naming_it_and_the_way_out(tmp_table: bool, project: Path,
                                                                   prepared: Path) -> None:
    _study(project, prepared)
    db = project / "mlruns" / "mlflow.db"
    _half_created(db, tmp_table=tmp_table)
    before = db.read_bytes()
    for argv in (("study", "plan", "st"), ("report", "st")):
        res = run_i2ploc(*argv, cwd=project)
        line = assert_one_error_line(res, code=2, needle="half-created")
        assert str(db) in line and f"rm {db}" in line, line
    assert db.read_bytes() == before  # the check reads only
    db.unlink()  # the way out the line names
    res = run_i2ploc("study", "plan", "st", cwd=project)
    assert res.code == 0, res.stderr


def test_older_store_with_runs_is_not_called_half_created(project: Path, prepared: Path) -> None:
    _study(project, prepared)
    db = project / "mlruns" / "mlflow.db"
    _half_created(db, tmp_table=False, runs=2)
    res = run_i2ploc("study", "plan", "st", cwd=project)
    line = assert_one_error_line(res, code=2, needle="mlflow db upgrade")
    assert "2 runs" in line and "back it up" in line


def _wait_for(pred, *, timeout: float) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.02)
    return False


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.7, 1.5, 3.0])
def test_kill_9_while_the_store_is_created_leaves_no_store_or_a_whole_one(delay: float, project: Path,
                                                                          prepared: Path) -> None:
    """`i2ploc ui` creates the store before it starts the server (as `study run` does at its first
    record); killed at `delay` s after the creation began, the next command works."""
    _study(project, prepared)
    folder = project / "mlruns"
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{folder / 'mlflow.db'}"}
    proc = subprocess.Popen([str(ENTRY_POINT), "ui", "--port", str(_closed_port())], cwd=project, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        assert _wait_for(lambda: any(folder.glob(".mlflow.db.creating-*")), timeout=60), "creation never began"
        time.sleep(delay)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    db = folder / "mlflow.db"
    if db.exists():  # complete: MLflow's whole schema at its newest revision
        con = sqlite3.connect(db)
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        con.close()
        assert "alembic_version" in tables and not any(t.startswith("_alembic_tmp_") for t in tables)
    res = run_i2ploc("study", "plan", "st", cwd=project)
    assert res.code == 0 and "Traceback" not in res.stderr, res.stderr
    # The next write creates the store (or opens the whole one) and removes the killed creator's temporary file.
    write = "from orchestrator import tracking; tracking.experiment_id('after-kill')"
    subprocess.run([str(ENTRY_POINT.parent / "python"), "-c", write], cwd=project, env=env, check=True, timeout=120,
                   capture_output=True)
    assert db.is_file() and not any(folder.glob(".mlflow.db.creating-*"))
    res = run_i2ploc("study", "plan", "st", cwd=project)
    assert res.code == 0 and "Traceback" not in res.stderr, res.stderr


def test_an_http_server_that_is_not_mlflow_is_one_line(project: Path, prepared: Path) -> None:
    import http.server
    import threading

    class NotFound(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            self.send_error(404)

        def log_message(self, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), NotFound)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        _study(project, prepared)
        res = run_i2ploc("study", "plan", "st", cwd=project, timeout=60,
                         env={"MLFLOW_TRACKING_URI": f"http://127.0.0.1:{server.server_address[1]}"})
    finally:
        server.shutdown()
    assert_one_error_line(res, code=2, needle="not as an MLflow tracking server (HTTP 404")


@pytest.mark.slow
def test_a_real_tracking_server_passes_the_probe(project: Path, prepared: Path, tmp_path: Path) -> None:
    _study(project, prepared)
    port = _closed_port()
    server = subprocess.Popen([str(ENTRY_POINT.parent / "mlflow"), "server", "--backend-store-uri",
                               f"sqlite:///{tmp_path / 'server.db'}", "--host", "127.0.0.1", "--port", str(port),
                               "--workers", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        import urllib.request

        def up() -> bool:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2):
                    return True
            except OSError:
                return False

        assert _wait_for(up, timeout=120), "mlflow server did not start"
        res = run_i2ploc("study", "plan", "st", cwd=project, timeout=120,
                         env={"MLFLOW_TRACKING_URI": f"http://127.0.0.1:{port}"})
        assert res.code == 0 and "1 runs" in res.stdout, res.stderr
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)
