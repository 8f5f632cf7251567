"""Model speed on CPU: tiny training step, paper-preset inference time and peak memory.

    python benchmarks/bench_models.py [--threads 2] [--repeats 10] [--part all|tiny|paper]

Prints a Markdown snippet for BENCHMARKS.md on stdout. Each part runs in its own process so
that the peak resident memory (ru_maxrss) of the paper forward is not mixed with the other.
Measure on a quiet machine: timings on a shared one say little.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.config import MODEL_PRESETS, ModelConfig  # noqa: E402
from models.i2ploc import build_model  # noqa: E402
from orchestrator.data.grouping import group_batch  # noqa: E402

log = logging.getLogger("bench_models")


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def _group(points: torch.Tensor, cfg: ModelConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The data path's grouping (open3d FPS + KD-tree kNN), as the loader workers run it."""
    neigh, centers = group_batch(points.numpy(), num_groups=cfg.point_tokens, group_size=cfg.group_size)
    return torch.from_numpy(neigh), torch.from_numpy(centers)


def bench_tiny(*, repeats: int, batch: int = 8) -> dict[str, float]:
    """One optimiser-free training step (forward + backward of both towers) of the tiny preset."""
    cfg = ModelConfig(**MODEL_PRESETS["tiny"])
    torch.manual_seed(0)
    model = build_model(cfg).train()
    g = torch.Generator().manual_seed(0)
    image = torch.randn(batch, 3, *cfg.image_size, generator=g)
    neigh, centers = _group(torch.randn(batch, 2048, 3, generator=g) * 20, cfg)
    times = []
    for i in range(repeats + 2):  # two warm-up steps
        model.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        img, pc = model(image, neigh, centers)
        (img.descriptor @ pc.descriptor.T).logsumexp(dim=1).mean().backward()
        if i >= 2:
            times.append(time.perf_counter() - t0)
    return {"step_s": statistics.median(times), "step_min_s": min(times), "batch": batch}


def bench_paper(*, repeats: int, num_points: int = 20480) -> dict[str, float]:
    """No-grad inference of the paper preset at batch 1: grouping, image tower, point tower."""
    cfg = ModelConfig(**MODEL_PRESETS["paper"])
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    g = torch.Generator().manual_seed(0)
    image = torch.randn(1, 3, *cfg.image_size, generator=g)
    points = torch.randn(1, num_points, 3, generator=g) * 20
    parts: dict[str, list[float]] = {"group_s": [], "image_s": [], "point_s": []}
    with torch.no_grad():
        for _ in range(repeats):
            t0 = time.perf_counter()
            neigh, centers = _group(points, cfg)
            t1 = time.perf_counter()
            model.encode_image(image)
            t2 = time.perf_counter()
            model.encode_points(neigh, centers)
            t3 = time.perf_counter()
            for key, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2), strict=True):
                parts[key].append(dt)
    out = {k: statistics.median(v) for k, v in parts.items()}
    out["total_s"] = sum(out.values())
    out["peak_rss_mib"] = _peak_rss_mib()
    out["num_points"] = num_points
    return out


def _run_part(part: str, *, threads: int, repeats: int) -> dict[str, float]:
    """Run one part in a fresh interpreter and read its JSON result."""
    cmd = [sys.executable, __file__, "--part", part, "--threads", str(threads), "--repeats", str(repeats), "--json"]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def markdown(tiny: dict[str, float], paper: dict[str, float], *, threads: int) -> str:
    lines = [
        f"### Models on CPU ({threads} threads, torch {torch.__version__}, {platform.processor() or platform.machine()})",
        "",
        "| measurement | value |",
        "|---|---|",
        f"| tiny preset, forward + backward, batch {tiny['batch']} | {tiny['step_s']:.3f} s (min {tiny['step_min_s']:.3f} s) |",
        f"| paper preset, no-grad forward, batch 1: grouping ({paper['num_points']} pts -> 3072 x 32) "
        f"| {paper['group_s']:.2f} s |",
        f"| paper preset: image tower + NetVLAD (2049 tokens) | {paper['image_s']:.2f} s |",
        f"| paper preset: point tower + NetVLAD (3072 tokens) | {paper['point_s']:.2f} s |",
        f"| paper preset: total | {paper['total_s']:.2f} s |",
        f"| paper preset: peak RSS of the process | {paper['peak_rss_mib']:.0f} MiB |",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=10, help="timed repeats (tiny); paper uses max(1, repeats // 5)")
    parser.add_argument("--part", choices=["all", "tiny", "paper"], default="all")
    parser.add_argument("--json", action="store_true", help="print the part's raw result as JSON")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    torch.set_num_threads(args.threads)
    paper_repeats = max(1, args.repeats // 5)
    if args.part == "tiny":
        result = bench_tiny(repeats=args.repeats)
    elif args.part == "paper":
        result = bench_paper(repeats=paper_repeats)
    else:
        log.info("tiny preset training step ...")
        tiny = _run_part("tiny", threads=args.threads, repeats=args.repeats)
        log.info("paper preset inference ...")
        paper = _run_part("paper", threads=args.threads, repeats=args.repeats)
        sys.stdout.write(markdown(tiny, paper, threads=args.threads))
        return
    sys.stdout.write((json.dumps(result) if args.json else str(result)) + "\n")


if __name__ == "__main__":
    main()
