"""Tracking overhead: the same tiny run with MLflow tracking on and off (target: < 3%).

Runs `execute_run` alternately with `tracking_enabled=False` and `True` (default logging
cadence: step metrics every train.log_every optimiser steps, one log_batch per flush) on a
fresh SQLite store, `--repeats` times each, and compares the median wall times of the whole
run (training, validation every epoch, test, provenance, artifacts). The store is created before
timing: its one-off schema migration is not part of a run's cost.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_tracking.py --data data/synth [--epochs 2] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from orchestrator import tracking
from orchestrator.config import resolve_config
from orchestrator.log import setup_logging
from orchestrator.runner import execute_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra key=value overrides")
    args = ap.parse_args()
    setup_logging(quiet=False)
    from orchestrator.config import parse_set_options

    cfg = resolve_config(preset="tiny", overrides={"data.path": args.data, "train.epochs": args.epochs,
                                                   **parse_set_options(args.sets)})
    work = Path(tempfile.mkdtemp(prefix="bench-tracking-"))
    os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{work / 'mlflow.db'}"
    tracking.experiment_id("bench-tracking")  # schema migration + experiment outside the timings
    times: dict[bool, list[float]] = {False: [], True: []}
    try:
        for i in range(args.repeats):
            for enabled in (False, True):
                run_dir = work / f"run-{i}-{int(enabled)}"
                t0 = time.perf_counter()
                out = execute_run(cfg, run_dir=run_dir, experiment="bench-tracking", run_name=run_dir.name,
                                  tracking_enabled=enabled)
                times[enabled].append(time.perf_counter() - t0)
                if out.status != "FINISHED":
                    raise SystemExit(f"run failed: {out.error}")
                print(f"repeat {i} tracking {'on ' if enabled else 'off'}: {times[enabled][-1]:.1f} s")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    off, on = statistics.median(times[False]), statistics.median(times[True])
    print(f"median off {off:.1f} s, on {on:.1f} s: overhead {100 * (on - off) / off:+.1f}% (target < 3%)")


if __name__ == "__main__":
    main()
