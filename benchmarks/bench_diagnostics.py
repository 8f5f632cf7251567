"""Rendering overhead of the per-run diagnostics against the run itself (target: under 10%).

    python benchmarks/bench_diagnostics.py --data DIR [--preset tiny] [--out DIR] [--set key=value ...]

Trains one run of the preset on DIR with tracking off (orchestrator.runner.execute_run), then loads
its best checkpoint and times `write_run_diagnostics` on the test split (the same inputs the run
engineer passes in). Prints the run time, the rendering time and their ratio; the PNGs stay in --out.
Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from models.i2ploc import build_model
from orchestrator.config import parse_set_options, resolve_config
from orchestrator.data.datasets import build_datasets
from orchestrator.diagnostics import write_run_diagnostics
from orchestrator.runner import execute_run
from orchestrator.train import encode_split


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a prepared dataset (i2ploc data synth --out ...)")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--out", default=None, help="folder for the run and its PNGs (default: a temp folder)")
    ap.add_argument("--set", action="append", default=[], dest="sets")
    args = ap.parse_args()
    overrides = {"data.path": args.data, **parse_set_options(args.sets)}
    cfg = resolve_config(preset=args.preset, overrides=overrides)
    out = Path(args.out or tempfile.mkdtemp(prefix="i2ploc-bench-diag-"))
    run_dir = out / "run"

    outcome = execute_run(cfg, run_dir=run_dir, experiment="bench-diagnostics", run_name="tiny",
                          tracking_enabled=False, device="cpu")
    if outcome.status != "FINISHED":
        raise SystemExit(f"the run ended {outcome.status}: {outcome.error}")

    model = build_model(cfg.model)
    model.load_state_dict(torch.load(run_dir / "best.pt", map_location="cpu", weights_only=True)["model"])
    datasets = build_datasets(data=cfg.data, model=cfg.model, seed=cfg.train.seed)
    enc = encode_split(model=model, split=datasets.test, batch_size=cfg.eval.batch_size, device=torch.device("cpu"),
                       precision="fp32")
    t0 = time.perf_counter()
    paths = write_run_diagnostics(
        model=model, split=datasets.test,
        query_descriptors=enc["img"] / np.linalg.norm(enc["img"], axis=1, keepdims=True),
        database_descriptors=enc["pc"] / np.linalg.norm(enc["pc"], axis=1, keepdims=True),
        query_positions=enc["img_pos"], database_positions=enc["pc_pos"],
        positive_radius=cfg.eval.positive_radius, no_positive=cfg.eval.no_positive, out_dir=out / "plots",
    )
    render_s = time.perf_counter() - t0
    print(f"run ({args.preset}, {cfg.train.epochs} epochs, tracking off): {outcome.duration_s:.1f} s")
    print(f"diagnostics: {len(paths)} PNGs in {render_s:.1f} s -> {out / 'plots'}")
    print(f"overhead: {100 * render_s / outcome.duration_s:.1f}% of the run (target < 10%)")


if __name__ == "__main__":
    main()
