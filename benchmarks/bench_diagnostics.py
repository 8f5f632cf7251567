"""Rendering overhead of the per-run diagnostics against the run itself (target: under 10%).

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_diagnostics.py [--data DIR] [--preset tiny]
        [--out DIR] [--set key=value ...]

Trains one run of the preset exactly as `execute_run` does (datasets, `train`), tracking off, and
reads how long the wired-in `write_diagnostics` took at its end (test split, best checkpoint, the
evaluation's own descriptors and retrieval). Both times come from the same run, so a machine
that others load slows both alike. Without --data it uses data/synth when present, else
synthesises the tiny world (3 sequences of 60 frames, seed 0) into --out first (not timed).
Prints the run time, the rendering time and their ratio; the PNGs stay in --out/run/plots.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from pathlib import Path

from orchestrator.config import parse_set_options, resolve_config
from orchestrator.data.datasets import build_datasets
from orchestrator.data.synth import synthesize
from orchestrator.runner import evaluate_test_split
from orchestrator.train import train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="a prepared dataset (default: data/synth, else a tiny synthetic one)")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--out", default=None, help="folder for the run and its PNGs (default: a temp folder)")
    ap.add_argument("--set", action="append", default=[], dest="sets")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = Path(args.out or tempfile.mkdtemp(prefix="i2ploc-bench-diag-"))
    data = args.data
    if data is None:
        data = "data/synth"
        if not (Path(data) / "dataset.yaml").is_file():
            data = str(out / "world")
            if not (Path(data) / "dataset.yaml").is_file():
                synthesize(out=Path(data), preset="tiny", sequences=3, seed=0, frames=60)
    cfg = resolve_config(preset=args.preset, overrides={"data.path": data, **parse_set_options(args.sets)})

    shutil.rmtree(out / "run", ignore_errors=True)  # a fresh run, not a resume of an earlier one
    t0 = time.monotonic()
    datasets = build_datasets(data=cfg.data, model=cfg.model, seed=cfg.train.seed)
    result = train(cfg, datasets=datasets, run_dir=out / "run", device="cpu")
    diag = evaluate_test_split(cfg, datasets=datasets, checkpoint=result.best_checkpoint, plots_dir=out / "run" / "plots",
                               device="cpu").diagnostics
    run_s = time.monotonic() - t0
    if diag.error:
        raise SystemExit(f"diagnostics failed: {diag.error}")
    print(f"run ({args.preset}, {result.epochs_done} epochs, {len(datasets.test.queries)} test queries, "
          f"{len(datasets.test.database)} submaps, tracking off): {run_s:.1f} s")
    print(f"diagnostics: {len(diag.plots)} PNGs in {diag.seconds:.2f} s -> {out / 'run' / 'plots'}")
    print(f"overhead: {100 * diag.seconds / run_s:.1f}% of the run (target < 10%)")


if __name__ == "__main__":
    main()
