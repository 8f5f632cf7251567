"""A trivial run function with execute_run's signature, for queue tests that must be fast.

It is a real run as far as the orchestration sees it: a real MLflow run (tracking.py, SQLite
store) that resumes inside the same run from its run_dir, epochs that take real time, per-query
test outcomes logged as the runner logs them, and a line per start / finish in a log file so
that tests can count executions. Only the training is replaced by sleeping (and torch is not
imported, which keeps worker start-up short).
"""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from orchestrator import tracking
from orchestrator.config import RunConfig, config_hash
from orchestrator.util import atomic_write

FAIL_TEMPERATURE = 0.123  # a config with this loss.temperature fails (the tests' failing row)
QUERIES = 60


@dataclass
class Outcome:  # the fields of runner.RunOutcome that the queue reads
    run_id: str
    status: str
    metrics: dict[str, float]
    error: str | None
    duration_s: float


def sleepy_run(
    cfg: RunConfig,
    *,
    run_dir: Path,
    experiment: str,
    run_name: str,
    tags: Mapping[str, str] | None = None,
    parent_run_id: str | None = None,
    epoch_callback: Callable[[int, Mapping[str, float]], None] | None = None,
    quiet: bool = True,
    step_callback: Callable[[int, int, int], None] | None = None,
    checkpoint_every_s: float | None = None,
) -> Outcome:
    t0 = time.monotonic()
    epoch_s = float(os.environ.get("I2PLOC_TEST_EPOCH_S", "0.1"))
    log = Path(os.environ["I2PLOC_TEST_LOG"])
    run_dir.mkdir(parents=True, exist_ok=True)
    marker, progress = run_dir / "run_id", run_dir / "epoch"
    h = config_hash(cfg)
    if marker.exists():
        tracker = tracking.reopen_run(run_id=marker.read_text())
    else:
        tracker = tracking.start_run(experiment=experiment, run_name=run_name,
                                     tags={"i2ploc.config_hash": h, **(tags or {})}, parent_run_id=parent_run_id)
        _write(marker, tracker.run_id)
    start = int(progress.read_text()) if progress.exists() else 0
    _append(log, f"start {h} {os.getpid()} {start}")
    for epoch in range(start + 1, cfg.train.epochs + 1):
        time.sleep(epoch_s)
        _write(progress, str(epoch))
        if epoch_callback:
            epoch_callback(epoch, {"val/recall@1": 0.5})
    if cfg.loss.temperature == FAIL_TEMPERATURE:
        tracker.terminate(status="FAILED", error="asked to fail")
        return Outcome(run_id=tracker.run_id, status="FAILED", metrics={}, error="asked to fail",
                       duration_s=time.monotonic() - t0)
    # Per-query outcomes: rows with a larger euc_weight retrieve better (so a report has differences).
    rng = random.Random(h)
    p_hit = min(0.9, 0.3 + 0.2 * cfg.loss.euc_weight)
    lines = ["query,first_positive_rank,top1_index,top1_similarity,top1_distance,has_positive"]
    hits = 0
    for q in range(QUERIES):
        rank = 1 if rng.random() < p_hit else rng.randint(2, 30)
        hits += rank == 1
        lines.append(f"{q},{rank},{q},{rng.random()!r},1.0,1")
    tracking.log_file_text(tracker, text="\n".join(lines) + "\n", name="test_queries_2d3d.csv")
    metrics = {"test/recall_at_1": hits / QUERIES}
    tracker.log_metrics(metrics, step=cfg.train.epochs)
    tracker.terminate(status="FINISHED")
    _append(log, f"finish {h} {os.getpid()}")
    return Outcome(run_id=tracker.run_id, status="FINISHED", metrics={"test/recall@1": hits / QUERIES}, error=None,
                   duration_s=time.monotonic() - t0)


def _append(path: Path, line: str) -> None:
    with path.open("a") as f:  # one short write per line: O_APPEND keeps lines whole across processes
        f.write(line + "\n")


def _write(path: Path, text: str) -> None:
    atomic_write(path, text)
