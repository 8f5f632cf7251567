"""Loader throughput: samples/s of the training and evaluation-database Datasets, per preset.

For each preset (tiny, small by default) it measures, on a synthetic dataset:
- cold: the grouping cache is empty (subsample + open3d FPS + kNN in every item, plus the
  cache writes);
- warm: every cache entry the pass needs exists (training: all TRAIN_SUBSAMPLE_POOL subsamples
  of every submap; evaluation: the fixed subsample).
Images are decoded, resized, jittered (train) and normalised in both. The DataLoader uses the
preset's batch size and `--workers` worker processes; the first batch is timed too (worker
start-up is part of an epoch).

    python benchmarks/bench_loader.py                      # generates a small synthetic set in a temp dir
    python benchmarks/bench_loader.py --dataset data/synth  # an existing prepared dataset (its cache is cleared!)

Prints a Markdown table to stdout. Run it on a quiet machine: the numbers are wall-clock.
"""

from __future__ import annotations

import argparse
import logging
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Dataset

from orchestrator.config import resolve_config
from orchestrator.data.datasets import (
    TRAIN_SUBSAMPLE_POOL,
    DatabaseSubmaps,
    TrainPairs,
    build_datasets,
    derive_seed,
)

log = logging.getLogger("bench_loader")


def _time_pass(dataset: Dataset, *, batch_size: int, workers: int, limit: int) -> float:
    """Samples per second over the first `limit` items (one pass, in order)."""
    subset = torch.utils.data.Subset(dataset, range(min(limit, len(dataset))))
    loader = DataLoader(subset, batch_size=batch_size, num_workers=workers, shuffle=False,
                        persistent_workers=False)
    start = time.perf_counter()
    seen = 0
    for batch in loader:
        seen += len(batch["index"])
    return seen / (time.perf_counter() - start)


def _warm_train(train: TrainPairs, *, limit: int) -> None:
    for rec in train.records[:limit]:
        for j in range(TRAIN_SUBSAMPLE_POOL):
            train.submaps.groups(rec.submap, subsample_seed=derive_seed(train.seed, "train", rec.submap, j))


def _warm_eval(database: DatabaseSubmaps, *, limit: int) -> None:
    for i in range(min(limit, len(database))):
        database[i]


def bench_preset(*, dataset: Path, preset: str, workers: int, limit: int) -> list[dict[str, object]]:
    cfg = resolve_config(preset=preset, overrides={"data.path": str(dataset), "data.workers": workers})
    built = build_datasets(data=cfg.data, model=cfg.model, seed=0)
    cache_dir = dataset / ".cache" / "groups"
    rows = []
    for split, ds, batch, warm in (
        ("train", built.train, cfg.train.batch_size, lambda: _warm_train(built.train, limit=limit)),
        ("eval database", built.val.database, cfg.eval.batch_size,
         lambda: _warm_eval(built.val.database, limit=limit)),
    ):
        shutil.rmtree(cache_dir, ignore_errors=True)
        cold = _time_pass(ds, batch_size=batch, workers=workers, limit=limit)
        warm()
        hot = _time_pass(ds, batch_size=batch, workers=workers, limit=limit)
        rows.append({
            "preset": preset, "split": split, "items": min(limit, len(ds)), "batch": batch, "workers": workers,
            "N": cfg.data.num_points, "G x k": f"{cfg.model.point_tokens} x {cfg.model.group_size}",
            "image": "x".join(map(str, cfg.model.image_size)), "cold": cold, "warm": hot,
        })
        log.info("%s %s: cold %.1f samples/s, warm %.1f samples/s", preset, split, cold, hot)
    return rows


def markdown(rows: list[dict[str, object]]) -> str:
    head = ["preset", "split", "items", "batch", "workers", "N", "G x k", "image", "cold", "warm"]
    lines = [
        f"Loader throughput (samples/s), {platform.processor() or platform.machine()}, "
        f"torch {torch.__version__}, {torch.get_num_threads()} intra-op threads",
        "",
        "| " + " | ".join(h if h not in ("cold", "warm") else f"{h} (samples/s)" for h in head) + " |",
        "|" + "|".join("---" for _ in head) + "|",
    ]
    for r in rows:
        cells = [f"{r[h]:.1f}" if h in ("cold", "warm") else str(r[h]) for h in head]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=None, help="prepared dataset (default: synthesize one)")
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"], choices=["tiny", "small", "paper"])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--items", type=int, default=64, help="items timed per pass")
    parser.add_argument("--frames", type=int, default=60, help="frames per synthetic sequence")
    parser.add_argument("--sequences", type=int, default=3, help="synthetic sequences (train = all but 2)")
    parser.add_argument("--synth-preset", default="small", choices=["tiny", "small", "paper"],
                        help="render size of the synthetic dataset (small stores 256x512 panoramas)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)

    tmp = None
    dataset = args.dataset
    if dataset is None:
        from orchestrator.data.synth import synthesize

        tmp = Path(tempfile.mkdtemp(prefix="bench-loader-"))
        dataset = tmp / "synth"
        start = time.perf_counter()
        synthesize(out=dataset, preset=args.synth_preset, sequences=args.sequences, seed=0, frames=args.frames)
        log.info("synthesized %s in %.1f s", dataset, time.perf_counter() - start)
    try:
        rows = [r for p in args.presets
                for r in bench_preset(dataset=dataset, preset=p, workers=args.workers, limit=args.items)]
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    sys.stdout.write(markdown(rows) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
