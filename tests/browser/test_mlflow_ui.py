"""The MLflow UI over a study's store, checked in a real headless Chromium.

A tiny study (2 rows x 2 seeds, 1 epoch each, on a small synthetic world) is run by the real
study runner (`i2ploc study run`), which writes an SQLite store: experiment = study, a parent run
per launch, a child run per row x seed tagged with row / seed / config hash, recall metrics and
PNG plots as artifacts. A real `mlflow server` (loopback, free port) serves it; Playwright drives
the system Chromium (/usr/bin/chromium, never a downloaded browser). Screenshots land in the
test's temporary folder (printed with -s); I2PLOC_UPDATE_DOCS_IMG=1 also refreshes
docs/img/mlflow-ui.png.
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
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from matplotlib.image import imread

from orchestrator import tracking
from orchestrator.cli import runs as runs_cli
from orchestrator.data.synth import synthesize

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


def _run_study(base: Path) -> Store:
    """What `i2ploc study run` leaves behind for a tiny study file."""
    world = base / "world"
    synthesize(out=world, preset="tiny", sequences=3, seed=0, frames=20)
    study_file = base / f"{STUDY}.yaml"
    study_file.write_text(yaml.safe_dump({
        "name": STUDY,
        "description": "browser test: two rows x two seeds, one epoch each on the tiny synthetic world",
        "base": {"preset": "tiny", "data": {"path": str(world), "workers": 0, "num_points": 1024},
                 "train": {"epochs": 1}},
        "seeds": SEEDS,
        "baseline": "baseline",
        "rows": ROWS,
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
                 parent_name=parents[0].run_name, children=children, plots=plots)


def _all_artifacts(run_id: str, uri: str, path: str | None = None) -> list[str]:
    out = []
    for item in tracking.list_artifacts(run_id, path, uri=uri):
        nested = tracking.list_artifacts(run_id, item, uri=uri)
        out.extend(_all_artifacts(run_id, uri, item) if nested and nested != [item] else [item])
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(f"{url}/health", timeout=5) as resp:
            return resp.status == 200
    except OSError:
        return False


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Store:
    return _run_study(tmp_path_factory.mktemp("mlflow-ui"))


@pytest.fixture(scope="module")
def server(store: Store) -> Iterator[str]:
    mlflow_bin = Path(sys.executable).with_name("mlflow")
    exe = str(mlflow_bin) if mlflow_bin.exists() else shutil.which("mlflow")
    assert exe, "the mlflow command is not installed next to this Python"
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    log_path = store.base / "server.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [exe, "server", "--backend-store-uri", store.uri, "--artifacts-destination", str(store.base / "artifacts"),
             "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
            cwd=store.base, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,  # own group: stop it whole
        )
    try:
        deadline = time.monotonic() + SERVER_START_S
        while not _answers(url):
            if proc.poll() is not None:
                pytest.fail(f"mlflow server exited with {proc.returncode}:\n{log_path.read_text()[-3000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"mlflow server did not answer within {SERVER_START_S} s:\n{log_path.read_text()[-3000:]}")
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


def test_experiment_lists_child_runs_with_row_seed_and_recall(store: Store, server: str, browser) -> None:
    page = browser.new_page()
    page.goto(f"{server}/#/experiments/{store.experiment_id}/runs")
    page.get_by_text(store.parent_name, exact=True).first.wait_for()
    shots = _shots(store)
    page.screenshot(path=str(shots / "experiment.png"))

    # children sit collapsed under their parent (the study launch): open it
    parent_row = page.get_by_role("row").filter(has=page.get_by_text(store.parent_name, exact=True)).first
    parent_row.locator('button[data-component-id*="runnamecellrenderer"]').first.click()
    for child in store.children:
        page.get_by_text(child.name, exact=True).first.wait_for()

    # the assistant side panel takes half the width: close it so that the added columns are drawn
    close_assistant = page.locator('button[data-component-id="mlflow.assistant.chat_panel.close"]')
    if close_assistant.count():
        close_assistant.first.click()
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
    page.screenshot(path=str(shots / "runs.png"))
    if os.environ.get("I2PLOC_UPDATE_DOCS_IMG") == "1":
        page.locator("main").first.screenshot(path=str(REPO / "docs" / "img" / "mlflow-ui.png"), scale="css")
    print(f"screenshots: {shots}")
    page.close()


def test_run_artifacts_show_the_plot_image(store: Store, server: str, browser) -> None:
    child = store.children[0]
    folder, _, name = store.plots[child.run_id][0].rpartition("/")
    page = browser.new_page()
    page.goto(f"{server}/#/experiments/{store.experiment_id}/runs/{child.run_id}/artifacts")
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
