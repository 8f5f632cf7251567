"""The learning check: tiny preset, default settings, at most 5 minutes of training on 2 CPU cores.

Pass: the selected checkpoint's TEST Recall@1 >= 4x the untrained model's test Recall@1 (the
same seed's initial weights, evaluated on the same test split), and on validation Recall@1 >= 3x
and Recall@20 >= 1.5x the untrained model's (epoch 0, logged in MLflow). The checkpoint is
selected on validation, never on test. The default synthetic dataset is created first when it is
missing (`i2ploc data synth --out data/synth` with its defaults; not part of the 5 minutes).

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_learning.py [--data data/synth] [--minutes 5]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from models.i2ploc import build_model
from orchestrator import tracking
from orchestrator.config import parse_set_options, resolve_config
from orchestrator.data.datasets import build_datasets
from orchestrator.data.layout import DEFAULT_LAYOUT
from orchestrator.log import setup_logging
from orchestrator.runner import execute_run
from orchestrator.train import evaluate_model, resolve_precision, seed_everything


def untrained_test_metrics(cfg) -> dict[str, float]:
    """Test metrics of the model as the run initialised it (the seed fixes the initial weights)."""
    seed_everything(cfg.train.seed)
    model = build_model(cfg.model)
    datasets = build_datasets(data=cfg.data, model=cfg.model, seed=cfg.train.seed)
    dev = torch.device("cpu")
    return evaluate_model(model=model, split=datasets.test, cfg=cfg, device=dev,
                          precision=resolve_precision(cfg.train.precision, device=dev)).metrics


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
        synthesize(out=Path(args.data), preset="tiny", seed=0, **DEFAULT_LAYOUT.synth_kwargs())  # = `data synth`
        print(f"synthesised {args.data} in {time.perf_counter() - t0:.0f} s")
    # Default settings of the tiny preset; only the time budget is added.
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
            ("val/recall@1", "val/recall@5", "val/recall@20", "val/max_f1", "train/epoch_loss")}
    epochs = sorted(hist["val/recall@1"])
    losses = sorted(hist.pop("train/epoch_loss").items())  # logged at the step that ends each epoch
    print(f"run {out.run_id}: {epochs[-1]} epochs in {wall / 60:.1f} min (incl. validation and test)")
    for e in epochs:
        loss = f"  train loss {losses[e - 1][1]:.3f}" if 0 < e <= len(losses) else ""
        print(f"  epoch {e:2d}: " + "  ".join(f"{k[4:]} {hist[k][e]:.3f}" for k in hist) + loss)
    r1_0, r20_0 = hist["val/recall@1"][0], hist["val/recall@20"][0]
    r1, r20 = out.metrics["val/recall@1"], out.metrics["val/recall@20"]  # the selected (best) checkpoint
    t1 = out.metrics["test/recall@1"]
    t1_0 = untrained_test_metrics(cfg)["recall@1"]
    ok_val = r1 >= 3 * r1_0 and r20 >= 1.5 * r20_0
    ok_test = t1 >= 4 * t1_0
    print(f"best epoch {int(out.metrics['best_epoch'])}: val R@1 {r1:.3f} vs untrained {r1_0:.3f} "
          f"({r1 / max(r1_0, 1e-9):.2f}x, need 3x); val R@20 {r20:.3f} vs {r20_0:.3f} "
          f"({r20 / max(r20_0, 1e-9):.2f}x, need 1.5x)")
    print(f"test R@1 {t1:.3f} vs untrained {t1_0:.3f} ({t1 / max(t1_0, 1e-9):.2f}x, need 4x); "
          f"test R@20 {out.metrics['test/recall@20']:.3f}")
    print("PASS" if ok_val and ok_test else "FAIL")
    raise SystemExit(0 if ok_val and ok_test else 1)


if __name__ == "__main__":
    main()
