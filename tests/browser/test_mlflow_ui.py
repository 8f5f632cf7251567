"""The MLflow UI over a study's store, checked in a real headless Chromium.

A tiny study (2 rows x 2 seeds, 1 epoch each, on a small synthetic world) is run by the real
study runner (`i2ploc study run`), which writes an SQLite store: experiment = study, a parent run
per launch, a child run per row x seed tagged with row / seed / config hash, recall metrics and
PNG plots as artifacts. A real `mlflow server` (loopback, free port) serves it; Playwright drives
the system Chromium (/usr/bin/chromium, never a downloaded browser). Screenshots land in the
test's temporary folder (printed with -s); I2PLOC_UPDATE_DOCS_IMG=1 also refreshes the README's
docs/img/mlflow-runs.png, docs/img/mlflow-compare.png and docs/img/optuna-dashboard.png.

The same study is then tuned (`i2ploc tune run`, 3 one-epoch trials of one row), and a real
optuna-dashboard is started on the storage `i2ploc ui` picks: the tuning journal, not the work
queue's, with the objective named.

MLflow 3.18 picks an experiment's view (GenAI or model training) from the sidebar switch, which
the browser remembers and which starts on GenAI; our links carry `workflowType=machine_learning`
(tracking.experiment_page), and the test opens the experiment through such a link in a fresh
browser profile.
"""

from __future__ import annotations

import getpass
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from matplotlib.image import imread

from orchestrator import tags as T
from orchestrator import tracking
from orchestrator.cli import runs as runs_cli
from orchestrator.cli import ui as ui_cli
from orchestrator.data.lineage import dataset_digest
from orchestrator.data.synth import synthesize
from orchestrator.storage import DEFAULT_QUEUE_DIR, default_journal_path

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
REPO = Path(__file__).resolve().parents[2]
STUDY = "ui-demo"
ROWS = {"baseline": {"model.saliency": False}, "attn": {"model.saliency": True}}
SEEDS = [0, 1]
RECALL_KEY = "test/recall@1"  # the UI shows it under its stored name, tracking.mlflow_key(RECALL_KEY)
STUDY_RUN_S = 900  # 4 one-epoch tiny runs on a loaded 2-core machine
TUNE_TRIALS = 3
TUNE_ROW = "attn"
OBJECTIVE = "val/ap"  # continuous: one-epoch trials on 8 validation queries often tie on R@1
SERVER_START_S = 240  # importing mlflow and checking the store's schema takes a while on such a machine
UI_TIMEOUT_MS = 90_000


@dataclass(frozen=True)
class Child:
    run_id: str
    name: str
    row: str
    seed: str
    recall: float  # test/recall@1 as the store holds it


@dataclass(frozen=True)
class Store:
    base: Path
    uri: str
    experiment_id: str
    parent_name: str
    children: list[Child]
    plots: dict[str, list[str]]  # run id -> its PNG artifacts
    world: Path  # the prepared dataset the runs read
    description: str  # the study file's description
    study_file: Path
    env: dict[str, str]


def _run_study(base: Path) -> Store:
    """What `i2ploc study run` leaves behind for a tiny study file."""
    world = base / "world"
    synthesize(out=world, preset="tiny", sequences=3, seed=0, frames=20)
    study_file = base / f"{STUDY}.yaml"
    description = "browser test: two rows x two seeds, one epoch each on the tiny synthetic world"
    study_file.write_text(yaml.safe_dump({
        "name": STUDY,
        "description": description,
        "base": {"preset": "tiny", "data": {"path": str(world), "workers": 0, "num_points": 1024},
                 "train": {"epochs": 1}},
        "seeds": SEEDS,
        "baseline": "baseline",
        "rows": ROWS,
        "tune": {"objective": OBJECTIVE, "n_trials": TUNE_TRIALS, "rows": [TUNE_ROW], "seeds": [100],
                 # one epoch often keeps the untrained epoch 0 as the selected checkpoint (ties go to the
                 # earliest); points per submap change the descriptors even then, so trials differ
                 "space": {"data.num_points": {"type": "int", "low": 512, "high": 2048},
                           "train.lr_image": {"low": 1e-5, "high": 1e-3, "log": True}}},
    }, sort_keys=False))
    uri = f"sqlite:///{base / 'mlflow.db'}"
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "orchestrator.cli.main", "study", "run", str(study_file), "-w", "1",
                           "-q"], cwd=base, env=env, capture_output=True, text=True, timeout=STUDY_RUN_S)
    assert done.returncode == 0, f"i2ploc study run failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    runs = tracking.find_runs(experiment=STUDY, uri=uri)
    parents = [r for r in runs if tracking.PARENT_TAG not in r.tags]
    children = [Child(run_id=r.run_id, name=r.run_name, row=r.tags[runs_cli.ROW_TAG], seed=r.tags[runs_cli.SEED_TAG],
                      recall=r.metrics[RECALL_KEY]) for r in runs if runs_cli.ROW_TAG in r.tags]
    assert len(parents) == 1 and len(children) == len(ROWS) * len(SEEDS)
    plots = {c.run_id: [p for p in _all_artifacts(c.run_id, uri) if p.endswith(".png")] for c in children}
    assert all(plots.values()), f"child runs without PNG artifacts: {plots}"
    return Store(base=base, uri=uri, experiment_id=tracking.experiment_id(STUDY, uri=uri),
                 parent_name=parents[0].run_name, children=children, plots=plots, world=world,
                 description=description, study_file=study_file, env=env)


def _all_artifacts(run_id: str, uri: str, path: str | None = None) -> list[str]:
    out = []
    for item in tracking.list_artifacts(run_id, path, uri=uri):
        nested = tracking.list_artifacts(run_id, item, uri=uri)
        out.extend(_all_artifacts(run_id, uri, item) if nested and nested != [item] else [item])
    return out


@dataclass(frozen=True)
class Tuned:
    parent_run_id: str  # the tune parent run in MLflow
    journal: Path  # what `i2ploc ui` hands to optuna-dashboard
    queue_journal: Path  # the study run's work queue


def _run_tune(store: Store) -> Tuned:
    """What `i2ploc tune run` leaves behind for the study's tune block (real one-epoch trials)."""
    done = subprocess.run([sys.executable, "-m", "orchestrator.cli.main", "tune", "run", str(store.study_file), "-q"],
                          cwd=store.base, env=store.env, capture_output=True, text=True, timeout=STUDY_RUN_S)
    assert done.returncode == 0, f"i2ploc tune run failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    [parent] = [r for r in tracking.find_runs(experiment=STUDY, uri=store.uri) if r.tags.get(T.KIND) == T.TUNE_KIND]
    journal = ui_cli.dashboard_storage(storage=None, study=None, queue_dir=store.base / DEFAULT_QUEUE_DIR)
    assert journal is not None
    return Tuned(parent_run_id=parent.run_id, journal=Path(journal),
                 queue_journal=store.base / default_journal_path(STUDY))


def _start(cmd: list[str], *, cwd: Path, log_path: Path, ready: str) -> tuple[subprocess.Popen[bytes], str]:
    """A server in its own process group, once `ready` answers 200."""
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + SERVER_START_S
    while not _answers(ready):
        if proc.poll() is not None:
            pytest.fail(f"{cmd[0]} exited with {proc.returncode}:\n{log_path.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            _stop(proc)
            pytest.fail(f"{cmd[0]} did not answer within {SERVER_START_S} s:\n{log_path.read_text()[-3000:]}")
        time.sleep(1)
    return proc, ready


def _stop(proc: subprocess.Popen[bytes]) -> None:
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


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
def store(tmp_path_factory: pytest.TempPathFactory) -> Store:
    return _run_study(tmp_path_factory.mktemp("mlflow-ui"))


@pytest.fixture(scope="module")
def tuned(store: Store) -> Tuned:
    return _run_tune(store)


def _exe(name: str) -> str:
    beside = Path(sys.executable).with_name(name)
    exe = str(beside) if beside.exists() else shutil.which(name)
    assert exe, f"the {name} command is not installed next to this Python"
    return exe


@pytest.fixture(scope="module")
def server(store: Store) -> Iterator[str]:
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    proc, _ = _start([_exe("mlflow"), "server", "--backend-store-uri", store.uri, "--artifacts-destination",
                      str(store.base / "artifacts"), "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
                     cwd=store.base, log_path=store.base / "server.log", ready=f"{url}/health")
    try:
        yield url
    finally:
        _stop(proc)


@pytest.fixture(scope="module")
def dashboard(store: Store, tuned: Tuned) -> Iterator[str]:
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    proc, _ = _start([_exe("optuna-dashboard"), str(tuned.journal), "--host", "127.0.0.1", "--port", str(port)],
                     cwd=store.base, log_path=store.base / "dashboard.log", ready=f"{url}/api/studies")
    try:
        yield url
    finally:
        _stop(proc)


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not found: install Debian's chromium (scripts/setup.sh --browser does it as root)")
    from playwright.sync_api import sync_playwright

    profile = tmp_path_factory.mktemp("chromium-profile")  # a fresh user-data-dir every session
    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(profile), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 1900, "height": 900},
        )
        context.set_default_timeout(UI_TIMEOUT_MS)
        try:
            yield context
        finally:
            context.close()


def _shots(store: Store) -> Path:
    d = store.base / "screenshots"
    d.mkdir(exist_ok=True)
    return d


def _close_assistant(page) -> None:
    """The assistant side panel takes a third of the width: close it so that tables are drawn whole."""
    close_assistant = page.locator('button[data-component-id="mlflow.assistant.chat_panel.close"]')
    if close_assistant.count():
        close_assistant.first.click()


def _docs_img(page_or_locator, name: str) -> None:
    if os.environ.get("I2PLOC_UPDATE_DOCS_IMG") == "1":
        page_or_locator.screenshot(path=str(REPO / "docs" / "img" / name), scale="css")


def test_experiment_opens_in_the_model_training_view(store: Store, server: str, browser) -> None:
    exp = tracking.client(store.uri).get_experiment(store.experiment_id)
    assert exp.tags[tracking.EXPERIMENT_KIND_TAG] == tracking.TRAINING_EXPERIMENT
    assert exp.tags[tracking.NOTE_TAG].startswith(store.description)
    page = browser.new_page()
    # the experiment's own address (no tab) in our model-training link form: MLflow picks the tab itself
    page.goto(f"{server}/#/experiments/{store.experiment_id}?{tracking.ML_VIEW}")
    page.get_by_text(store.parent_name, exact=True).first.wait_for()
    page.wait_for_url(re.compile(rf"#/experiments/{store.experiment_id}/runs\?"))
    assert "workflowType=machine_learning" in page.url
    page.get_by_text(store.description).first.wait_for()  # the study's description as the experiment's note
    # the GenAI view would show its overview skeleton and "Evaluation runs"; the training view neither
    assert page.get_by_text("Loading overview").count() == 0
    assert page.get_by_text("Evaluation runs", exact=True).count() == 0
    page.screenshot(path=str(_shots(store) / "experiment.png"))
    page.close()


def test_run_page_shows_dataset_source_and_creator(store: Store, server: str, browser) -> None:
    child = store.children[0]
    tags = tracking.get_run(child.run_id, uri=store.uri).tags
    page = browser.new_page()
    page.goto(tracking.run_page(server, store.experiment_id, child.run_id))
    about = page.get_by_text("About this run", exact=True).first
    about.wait_for()
    digest = dataset_digest(store.world)
    page.get_by_text(f"{store.world.name} ({digest})", exact=True).first.wait_for()  # the dataset input
    text = page.locator("main").first.inner_text()
    assert tags["mlflow.source.name"] == "i2ploc study run"
    assert "i2ploc study run" in text, text  # Source
    assert tags["mlflow.source.git.commit"][:7] in text  # ... with the commit
    assert f"Created by\n{getpass.getuser()}" in text
    assert "Train" in text  # the dataset's context
    page.screenshot(path=str(_shots(store) / "run.png"))
    page.close()


def test_compare_view_lists_the_child_runs(store: Store, server: str, browser) -> None:
    page = browser.new_page()
    page.goto(tracking.compare_page(server, store.experiment_id, [c.run_id for c in store.children]))
    page.get_by_text(f"Comparing {len(store.children)} Runs from 1 Experiment").first.wait_for()
    _close_assistant(page)
    for child in store.children:
        page.get_by_text(child.name, exact=True).first.wait_for()
    # the parallel-coordinates plot draws its axes (SVG text) after the table: wait for one
    page.locator("svg").get_by_text(tracking.mlflow_key("val/recall@1"), exact=True).first.wait_for()
    page.screenshot(path=str(_shots(store) / "compare.png"))
    _docs_img(page.locator("main").first, "mlflow-compare.png")
    page.close()


def test_experiment_lists_child_runs_with_row_seed_and_recall(store: Store, server: str, browser) -> None:
    page = browser.new_page()
    page.goto(tracking.experiment_page(server, store.experiment_id))
    page.get_by_text(store.parent_name, exact=True).first.wait_for()

    # children sit collapsed under their parent (the study launch): open it
    parent_row = page.get_by_role("row").filter(has=page.get_by_text(store.parent_name, exact=True)).first
    parent_row.locator('button[data-component-id*="runnamecellrenderer"]').first.click()
    for child in store.children:
        page.get_by_text(child.name, exact=True).first.wait_for()
    _close_assistant(page)
    # add the row and seed tags and the recall metric as columns, found through the column search
    recall_column = tracking.mlflow_key(RECALL_KEY)
    page.get_by_role("button", name="Columns", exact=True).click()
    search = page.get_by_placeholder("Search columns")
    for column in (runs_cli.ROW_TAG, runs_cli.SEED_TAG, recall_column):
        search.fill(column)
        page.locator(".du-bois-light-tree-title", has_text=re.compile(f"^{re.escape(column)}$")).first.click()
    page.keyboard.press("Escape")
    for column in (runs_cli.ROW_TAG, runs_cli.SEED_TAG, recall_column):
        page.get_by_role("columnheader", name=column, exact=True).first.wait_for()

    for child in store.children:
        name_cell = page.get_by_role("row").filter(has=page.get_by_text(child.name, exact=True)).first
        index = name_cell.get_attribute("row-index")
        # the grid splits one run over a pinned and a scrolling part: read both by row index
        cells = [c for part in page.locator(f'[role="row"][row-index="{index}"]').all_inner_texts()
                 for c in part.split("\n")]
        assert child.row in cells and child.seed in cells, f"{child.name}: row/seed tags not listed in {cells}"
        numbers = [float(c) for c in cells if re.fullmatch(r"-?\d+(\.\d+)?(e-?\d+)?", c)]
        assert any(abs(v - child.recall) < 1e-6 for v in numbers), f"{child.name}: {recall_column} not in {cells}"
    shots = _shots(store)
    page.screenshot(path=str(shots / "runs.png"))
    _docs_img(page.locator("main").first, "mlflow-runs.png")
    print(f"screenshots: {shots}")
    page.close()


def test_run_artifacts_show_the_plot_image(store: Store, server: str, browser) -> None:
    child = store.children[0]
    folder, _, name = store.plots[child.run_id][0].rpartition("/")
    page = browser.new_page()
    page.goto(f"{server}/#/experiments/{store.experiment_id}/runs/{child.run_id}/artifacts?{tracking.ML_VIEW}")
    if folder:
        page.get_by_text(folder, exact=True).first.click()
    page.get_by_text(name, exact=True).first.click()
    image = page.locator("img[src^='blob:']").first
    image.wait_for()
    page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=image.element_handle())
    size = image.evaluate("img => [img.naturalHeight, img.naturalWidth]")
    local = store.base / "fetched"
    expected = imread(tracking.download_artifact(child.run_id, f"{folder}/{name}" if folder else name, dst=local,
                                                 uri=store.uri)).shape[:2]
    assert tuple(size) == expected  # the PNG itself, decoded by the browser
    page.screenshot(path=str(_shots(store) / "artifact.png"))
    page.close()


def _get_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=60) as resp:
        assert resp.status == 200, url
        return json.loads(resp.read())


def test_optuna_dashboard_shows_the_tuning_study_with_its_objective(store: Store, tuned: Tuned, dashboard: str,
                                                                    browser) -> None:
    assert tuned.queue_journal.is_file() and tuned.journal != tuned.queue_journal  # the queue has a file of its own
    studies = _get_json(f"{dashboard}/api/studies")["study_summaries"]
    assert [st["study_name"] for st in studies] == [f"tune:{STUDY}:{TUNE_ROW}"]  # no `study:...` queue
    study_id = studies[0]["study_id"]
    importances = _get_json(f"{dashboard}/api/studies/{study_id}/param_importances")  # was HTTP 500 on the queue
    assert {p["name"] for p in importances["param_importances"][0]} == {"data.num_points", "train.lr_image"}
    page = browser.new_page()
    page.goto(f"{dashboard}/dashboard/studies/{study_id}")
    page.get_by_text(f"tune:{STUDY}:{TUNE_ROW}").first.wait_for()
    page.get_by_text(OBJECTIVE, exact=True).first.wait_for()  # the History plot's axis: the objective's name
    page.get_by_text("Hyperparameter Importance").first.wait_for()
    page.get_by_text("data.num_points", exact=True).first.wait_for()
    assert page.get_by_text("Objective 0").count() == 0
    page.screenshot(path=str(_shots(store) / "optuna-dashboard.png"))
    _docs_img(page, "optuna-dashboard.png")
    page.close()


def test_tune_parent_run_has_optunas_plots(store: Store, tuned: Tuned) -> None:
    names = _all_artifacts(tuned.parent_run_id, store.uri)
    assert {"plots/tune_history.png", "plots/tune_param_importances.png"} <= set(names), names
    local = tracking.download_artifact(tuned.parent_run_id, "plots/tune_history.png", dst=store.base / "tune-plots",
                                       uri=store.uri)
    assert imread(local).shape[0] >= 300
