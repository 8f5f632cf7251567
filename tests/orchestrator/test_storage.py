"""The work queue never shares a namespace with tuning, on real storages (journal files, PostgreSQL):
one `--storage` URL given to both `study run` and `tune run` leaves optuna-dashboard, opened on
that URL, with the tuning studies only, and the queue's own trials carry no metric."""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from pathlib import Path

import optuna
import pytest
import study_runfns
import tune_runfns
from optuna.storages.journal import JournalFileBackend, JournalStorage
from optuna.trial import TrialState

from orchestrator import queue as q
from orchestrator import tags as T
from orchestrator import tracking
from orchestrator import tune as tn
from orchestrator.cli import ui as ui_cli
from orchestrator.launch import run_study
from orchestrator.storage import QUEUE_SCHEMA, StorageError, open_storage, queue_journal, warn_old_queue
from orchestrator.study import load_study

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
STUDY_RUN_FN, TUNE_RUN_FN = study_runfns.sleepy_run, tune_runfns.quick_run

STUDY = """\
name: {name}
base: {{preset: tiny, train: {{epochs: 2}}}}
seeds: [0]
baseline: a
rows:
  a: {{loss.euc_weight: 0}}
  b: {{loss.euc_weight: 2}}
tune:
  objective: val/recall@1
  n_trials: 2
  pruner: none
  rows: [b]
  seeds: [1000]
  space:
    loss.euc_weight: {{low: 0.05, high: 20, log: true}}
"""


@pytest.fixture
def ws(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    monkeypatch.setenv("I2PLOC_TEST_LOG", str(tmp_path / "exec.log"))
    monkeypatch.setenv("I2PLOC_TEST_EPOCH_S", "0.05")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(HERE), str(REPO)]))
    monkeypatch.syspath_prepend(str(HERE))  # the run functions, for the tuner's in-process worker
    (tmp_path / "exec.log").touch()
    return tmp_path


def _study(ws: Path, name: str):
    path = ws / f"{name}.yaml"
    path.write_text(STUDY.format(name=name))
    return load_study(path)


# ----------------------------------------------------------------------------- journal files
@pytest.mark.parametrize("given, queue", [
    ("runs/x.journal", "runs/x.queue.journal"),
    ("runs/x.tune.journal", "runs/x.queue.journal"),
    ("runs/x.queue.journal", "runs/x.queue.journal"),
    ("runs/x", "runs/x.queue.journal"),
])
def test_a_journal_path_names_the_queue_its_sibling(given: str, queue: str) -> None:
    assert queue_journal(Path(given)) == Path(queue)


def test_defaults_are_two_files_and_tuning_refuses_the_queue_file(tmp_path: Path) -> None:
    assert Path(open_storage(None, study="s", queue_dir=tmp_path).url) == tmp_path / "s.queue.journal"
    assert Path(open_storage(None, study="s", queue_dir=tmp_path, purpose="tune").url) == tmp_path / "s.tune.journal"
    shared = str(tmp_path / "shared.journal")
    assert open_storage(shared, study="s", purpose="tune").url == shared  # tuning: the file as given
    assert open_storage(shared, study="s").url == str(tmp_path / "shared.queue.journal")
    with pytest.raises(StorageError, match="a work queue's journal"):
        open_storage(str(tmp_path / "shared.queue.journal"), study="s", purpose="tune")


def _queue_trials(storage: optuna.storages.BaseStorage, study: str) -> list[optuna.trial.FrozenTrial]:
    return optuna.load_study(study_name=q.queue_name(study), storage=storage).get_trials()


def _assert_queue_carries_no_metric(trials: list[optuna.trial.FrozenTrial], *, study: str) -> None:
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    assert len(done) == 2
    runs = {r.run_id: r for r in tracking.find_runs(experiment=study)}
    test_r1 = [runs[t.user_attrs[q.A_RUN_ID]].metrics[T.TEST_RECALL_1] for t in done]
    assert any(v != q.DONE_VALUE for v in test_r1)  # the runs had a test metric to leak ...
    for t in done:
        assert t.values == [q.DONE_VALUE]  # ... and the queue did not take it
        assert t.user_attrs["outcome"] == q.FINISHED


def test_one_journal_for_study_and_tune_leaves_the_dashboard_tuning_only(ws: Path) -> None:
    name = "sj"
    shared = ws / "shared.journal"
    study = _study(ws, name)
    assert run_study(study, workers=1, devices="cpu", storage=str(shared), run_fn=STUDY_RUN_FN,
                     log_report=False).complete
    [res] = tn.run_tune(study, storage=str(shared), run_fn=TUNE_RUN_FN)
    assert res.complete == 2
    # what optuna-dashboard reads when opened on the given file: the tuning study, nothing else
    seen = JournalStorage(JournalFileBackend(str(shared)))
    assert optuna.get_all_study_names(storage=seen) == [f"tune:{name}:b"]
    assert ui_cli.dashboard_storage(storage=str(shared), study=None) == str(shared)  # what `i2ploc ui` opens
    # the queue is in its sibling file, without test metrics on its trials
    queue_file = ws / "shared.queue.journal"
    assert queue_file.is_file()
    _assert_queue_carries_no_metric(_queue_trials(JournalStorage(JournalFileBackend(str(queue_file))), name),
                                    study=name)


def test_an_old_queue_beside_tuning_is_named_with_its_removal(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "old.journal"
    old = JournalStorage(JournalFileBackend(str(path)))
    optuna.create_study(study_name="study:old", storage=old, direction="maximize")  # as the previous version did
    optuna.create_study(study_name="tune:old:b", storage=old, direction="maximize")
    with caplog.at_level(logging.WARNING, logger="orchestrator.storage"):
        assert warn_old_queue(open_storage(str(path), study="old", purpose="tune")) == ["study:old"]
    assert "optuna delete-study" in caplog.text and "--study-name study:old" in caplog.text
    assert warn_old_queue(open_storage(str(tmp_path / "new.journal"), study="old", purpose="tune")) == []


# ----------------------------------------------------------------------------- PostgreSQL
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dashboard_study_names(url: str, *, cwd: Path) -> list[str]:
    """Start the real optuna-dashboard on `url` and ask its API which studies it lists."""
    port = _free_port()
    exe = Path(sys.executable).with_name("optuna-dashboard")
    log = cwd / "dashboard.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([str(exe), url, "--host", "127.0.0.1", "--port", str(port)], cwd=cwd,
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies", timeout=5) as resp:
                    return [s["study_name"] for s in json.loads(resp.read())["study_summaries"]]
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(f"optuna-dashboard did not answer:\n{log.read_text()[-2000:]}")
                time.sleep(0.5)
    finally:
        proc.terminate()
        proc.wait(timeout=20)


@pytest.mark.postgres
@pytest.mark.slow  # ~15 s idle (a PostgreSQL study, a tuning and optuna-dashboard); the journal case above is the default
def test_one_postgres_url_for_study_and_tune_leaves_the_dashboard_tuning_only(ws: Path, postgres_url: str) -> None:
    name = f"sp{uuid.uuid4().hex[:8]}"  # the server may outlive this session (.ci/run's): fresh names
    study = _study(ws, name)
    assert run_study(study, workers=2, devices="cpu", storage=postgres_url, run_fn=STUDY_RUN_FN,
                     log_report=False).complete
    [res] = tn.run_tune(study, storage=postgres_url, run_fn=TUNE_RUN_FN)
    assert res.complete == 2
    url = postgres_url.replace("postgresql://", "postgresql+psycopg2://", 1)
    names = optuna.get_all_study_names(storage=url)  # the URL's default schema: what the dashboard reads
    assert f"tune:{name}:b" in names and q.queue_name(name) not in names
    listed = _dashboard_study_names(url, cwd=ws)
    assert f"tune:{name}:b" in listed and not any(n.startswith("study:") for n in listed)
    # the queue is in its own schema of the same database, without test metrics on its trials
    qs = open_storage(postgres_url, study=name)
    assert q.queue_name(name) in optuna.get_all_study_names(storage=qs.storage)
    assert f"tune:{name}:b" not in optuna.get_all_study_names(storage=qs.storage)
    _assert_queue_carries_no_metric(_queue_trials(qs.storage, name), study=name)
    import sqlalchemy as sa

    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            tables = set(sa.inspect(conn).get_table_names(schema=QUEUE_SCHEMA))
    finally:
        engine.dispose()
    assert {"studies", "trials"} <= tables
