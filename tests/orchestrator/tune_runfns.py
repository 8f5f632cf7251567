"""A cheap run function with execute_run's signature, for tuning tests that must be fast.

Everything the tuner sees is real: an MLflow run (tracking.py, SQLite store) created as a child of
the tune parent, resumed inside the same run from its run_dir after a crash, a validation metric
after every epoch handed to the epoch callback, StopRun ending the run as execute_run does
(status from the exception, reason as a tag), a KeyboardInterrupt marking it KILLED. Only the
training is replaced: the validation Recall@1 of epoch e is q * e / epochs, where the quality q
depends smoothly on the loss parameters (best near euc_weight 2, hyp_weight 0.5, temperature
0.05), so a search has something to find and a pruner something to cut. A line per executed epoch
goes to $I2PLOC_TEST_LOG so that tests can count executions.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from orchestrator import tracking
from orchestrator.config import RunConfig, config_hash
from orchestrator.errors import StopRun
from orchestrator.runner import RunOutcome
from orchestrator.util import atomic_write

LOGGED = "val/recall@1"
QUERIES = 200  # the fake validation split's size


def quality(cfg: RunConfig) -> float:
    loss = cfg.loss
    d = ((math.log(loss.euc_weight) - math.log(2.0)) ** 2 + (math.log(loss.hyp_weight) - math.log(0.5)) ** 2
         + 4 * (math.log(loss.temperature) - math.log(0.05)) ** 2)
    return 0.2 + 0.7 * math.exp(-d / 4) + 0.01 * (cfg.train.seed % 7) / 7


def quick_run(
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
) -> RunOutcome:
    t0 = time.monotonic()
    epoch_s = float(os.environ.get("I2PLOC_TEST_EPOCH_S", "0.01"))
    log = Path(os.environ["I2PLOC_TEST_LOG"]) if os.environ.get("I2PLOC_TEST_LOG") else None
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
    q = quality(cfg)
    best = 0.0
    try:
        if start == 0 and epoch_callback:
            epoch_callback(0, {"val/recall@1": 0.0})
        for epoch in range(start + 1, cfg.train.epochs + 1):
            time.sleep(epoch_s)
            value = q * epoch / cfg.train.epochs
            best = max(best, value)
            tracker.log_metrics({LOGGED: value}, step=epoch)
            _write(progress, str(epoch))
            if log:
                with log.open("a") as f:
                    f.write(f"epoch {run_dir.parent.name} {run_dir.name} {epoch} {os.getpid()}\n")
            if epoch_callback:  # val/queries: the unit of the pruner's noise floor, as execute_run reports it
                epoch_callback(epoch, {"val/recall@1": value, "val/queries": QUERIES})
    except StopRun as stop:
        tracker.set_tags({tracking.STOP_REASON_TAG: stop.reason})
        tracker.terminate(status=stop.status)
        return RunOutcome(run_id=tracker.run_id, status=stop.status, metrics={}, error=None,
                          duration_s=time.monotonic() - t0)
    except KeyboardInterrupt:
        tracker.terminate(status="KILLED", error="interrupted")
        raise
    if cfg.loss.hyp_curvature > 0.9:  # the tests' way to ask for a failing run
        tracker.terminate(status="FAILED", error="asked to fail")
        return RunOutcome(run_id=tracker.run_id, status="FAILED", metrics={}, error="asked to fail",
                          duration_s=time.monotonic() - t0)
    metrics = {"val/recall@1": q, "test/recall@1": q * 0.9}
    tracker.log_metrics({LOGGED: q}, step=cfg.train.epochs)
    tracker.terminate(status="FINISHED")
    return RunOutcome(run_id=tracker.run_id, status="FINISHED", metrics=metrics, error=None,
                      duration_s=time.monotonic() - t0)


def _write(path: Path, text: str) -> None:
    atomic_write(path, text)
