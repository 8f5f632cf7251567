"""The learning check: tiny preset, default settings, at most 5 minutes of training on 2 CPU cores.

Pass: validation Recall@1 >= 3x and Recall@20 >= 1.5x the untrained model's (epoch 0) values,
both logged in MLflow. The default synthetic dataset is created first when it is missing
(`i2ploc data synth --out data/synth` with its defaults; not part of the 5 minutes).

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_learning.py [--data data/synth] [--minutes 5]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from orchestrator import tracking
from orchestrator.config import parse_set_options, resolve_config
from orchestrator.log import setup_logging
from orchestrator.runner import execute_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--threads", type=int, default=2, help="torch threads (the check is for 2 cores)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra key=value overrides")
    args = ap.parse_args()
    setup_logging(quiet=False)
    torch.set_num_threads(args.threads)
    if not (Path(args.data) / "dataset.yaml").is_file():
        from orchestrator.data.synth import synthesize

        t0 = time.perf_counter()
        synthesize(out=Path(args.data), preset="tiny", sequences=5, seed=0)
        print(f"synthesised {args.data} in {time.perf_counter() - t0:.0f} s")
    # Default settings (tiny: 8 epochs); only the time budget is added.
    over = {"data.path": args.data, "train.max_minutes": args.minutes, **parse_set_options(args.sets)}
    cfg = resolve_config(preset="tiny", overrides=over)
    name = f"learning-check-{time.strftime('%Y%m%d-%H%M%S')}"
    t0 = time.perf_counter()
    out = execute_run(cfg, run_dir=Path("outputs") / "bench" / name, experiment="bench-learning", run_name=name,
                      quiet=False)
    wall = time.perf_counter() - t0
    if out.status != "FINISHED":
        raise SystemExit(f"run {out.run_id} {out.status}: {out.error}")
    hist = {k: dict(tracking.metric_history(out.run_id, k)) for k in
            ("val/recall@1", "val/recall@5", "val/recall@20", "val/max_f1")}
    epochs = sorted(hist["val/recall@1"])
    print(f"run {out.run_id}: {epochs[-1]} epochs in {wall / 60:.1f} min (incl. validation and test)")
    for e in epochs:
        print(f"  epoch {e:2d}: " + "  ".join(f"{k[4:]} {hist[k][e]:.3f}" for k in hist))
    r1_0, r20_0 = hist["val/recall@1"][0], hist["val/recall@20"][0]
    r1, r20 = out.metrics["val/recall@1"], out.metrics["val/recall@20"]  # the selected (best) checkpoint
    ok = r1 >= 3 * r1_0 and r20 >= 1.5 * r20_0
    print(f"best epoch {int(out.metrics['best_epoch'])}: R@1 {r1:.3f} vs untrained {r1_0:.3f} "
          f"({r1 / max(r1_0, 1e-9):.2f}x, need 3x); R@20 {r20:.3f} vs {r20_0:.3f} "
          f"({r20 / max(r20_0, 1e-9):.2f}x, need 1.5x); test R@1 {out.metrics['test/recall@1']:.3f}")
    print("PASS" if ok else "FAIL")
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
