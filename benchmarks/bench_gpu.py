"""GPU benchmark of the paper preset (issue 15 item 5): training step, inference FPS per tower, peak memory.

For each precision (fp32, bf16 autocast; attention runs on `F.scaled_dot_product_attention`, the
model's default, and the SDPA backends torch enables are recorded) and each point-token count
(3072, the paper's default, and 4096, its largest ablation):
- the training step at batch 4 (forward, InfoNCE + relation loss, backward, SGD step; the
  paper's optimiser groups and frozen blocks), min / median / max over --steps after --warmup;
- inference FPS of the image tower (one panorama 512x1024) and of the point tower (one submap of
  G x 32 groups), at batch 1 (latency) and --infer-batch (throughput), and of a pair
  (1 / (1/FPS_image + 1/FPS_point), the paper's Tab. 6 figure is 24.15 FPS on an RTX 4090);
- peak GPU memory of each (torch.cuda.max_memory_allocated).
Inputs are random tensors of the right shapes (grouping is not timed: the data path does it on
the CPU, in loader workers). Results go to OUT/gpu_bench.json and OUT/gpu_bench.md.

    benchmarks/gpu.sh [--out DIR]      # < 5 min on one H100
    benchmarks/gpu.sh --smoke          # the tiny preset on the CPU in seconds (tested not to crash)
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from models.i2ploc import build_model
from models.losses import build_loss
from orchestrator.config import resolve_config
from orchestrator.train import autocast, build_optimizer
from orchestrator.util import atomic_write

log = logging.getLogger("bench_gpu")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _peak_gib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None


def _timed(fn: Callable[[], Any], *, warmup: int, steps: int, device: torch.device) -> list[float]:
    for _ in range(warmup):  # allocation, kernel selection, cuDNN / SDPA autotuning
        fn()
    _sync(device)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return times


def _summary(times: list[float]) -> dict[str, float]:
    return {"min_s": min(times), "median_s": statistics.median(times), "max_s": max(times), "n": len(times)}


def _inputs(cfg: Any, *, batch: int, device: torch.device, gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    h, w = cfg.model.image_size
    g, k = cfg.model.point_tokens, cfg.model.group_size
    image = torch.randn(batch, 3, h, w, generator=gen).to(device)
    neigh = (torch.randn(batch, g, k, 3, generator=gen) * 0.3).to(device)
    centers = (torch.randn(batch, g, 3, generator=gen) * 10).to(device)
    return image, neigh, centers


def bench_config(*, preset: str, tokens: int, precision: str, device: torch.device, batch: int,
                 infer_batch: int, warmup: int, steps: int) -> dict[str, Any]:
    cfg = resolve_config(preset=preset, overrides={"model.point_tokens": tokens, "train.batch_size": batch})
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    model = build_model(cfg.model).to(device)
    loss_fn = build_loss(cfg.loss).to(device)
    opt, _ = build_optimizer(model=model, loss=loss_fn, train=cfg.train)
    out: dict[str, Any] = {"preset": preset, "point_tokens": tokens, "precision": precision, "batch": batch}

    image, neigh, centers = _inputs(cfg, batch=batch, device=device, gen=gen)

    def train_step() -> None:
        with autocast(device, precision):
            img, pc = model(image, neigh, centers)
        loss = loss_fn(img.descriptor.float(), pc.descriptor.float())["total"]
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    model.train()
    _reset_peak(device)
    times = _timed(train_step, warmup=warmup, steps=steps, device=device)
    out["train_step"] = {**_summary(times), "samples_per_s": batch / statistics.median(times),
                         "peak_memory_gib": _peak_gib(device)}
    model.eval()
    for b in sorted({1, infer_batch}):
        image, neigh, centers = _inputs(cfg, batch=b, device=device, gen=gen)
        calls = (("image", lambda image=image: model.encode_image(image)),
                 ("point", lambda neigh=neigh, centers=centers: model.encode_points(neigh, centers)))
        for tower, call in calls:
            def infer(call: Callable[[], Any] = call) -> None:
                with torch.inference_mode(), autocast(device, precision):
                    call()

            _reset_peak(device)
            t = _timed(infer, warmup=warmup, steps=steps, device=device)
            out[f"infer_{tower}_b{b}"] = {**_summary(t), "fps": b / statistics.median(t),
                                          "peak_memory_gib": _peak_gib(device)}
        fi, fp = out[f"infer_image_b{b}"]["fps"], out[f"infer_point_b{b}"]["fps"]
        out[f"infer_pair_b{b}_fps"] = 1.0 / (1.0 / fi + 1.0 / fp)
    return out


def environment(device: torch.device) -> dict[str, Any]:
    env: dict[str, Any] = {"torch": torch.__version__, "python": platform.python_version(), "device": str(device),
                           "torch_threads": torch.get_num_threads()}
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        env.update(gpu=props.name, gpu_memory_gib=props.total_memory / 2**30, cuda=torch.version.cuda,
                   cudnn=torch.backends.cudnn.version(),
                   sdpa={"flash": torch.backends.cuda.flash_sdp_enabled(),
                         "mem_efficient": torch.backends.cuda.mem_efficient_sdp_enabled(),
                         "math": torch.backends.cuda.math_sdp_enabled()},
                   bf16_supported=torch.cuda.is_bf16_supported(), tf32_matmul=torch.backends.cuda.matmul.allow_tf32)
    else:
        env.update(cpu=platform.processor() or platform.machine(),
                   cpu_capability=torch.backends.cpu.get_cpu_capability())
    return env


def markdown(results: dict[str, Any]) -> str:
    env = results["environment"]
    lines = [f"# GPU benchmark ({results['preset']} preset)", "",
             f"Device: {env.get('gpu', env.get('cpu'))} ({env['device']}), torch {env['torch']}, "
             f"CUDA {env.get('cuda', '-')}; command: `{results['command']}`; total {results['total_s']:.0f} s.", "",
             "| tokens | precision | train step median (min-max) ms | samples/s | train peak GiB "
             "| image FPS b1 / bN | point FPS b1 / bN | pair FPS b1 | infer peak GiB (point, bN) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results["runs"]:
        ts = r["train_step"]
        bn = results["infer_batch"]

        def gib(v: float | None) -> str:
            return "-" if v is None else f"{v:.2f}"

        lines.append(
            f"| {r['point_tokens']} | {r['precision']} | {ts['median_s'] * 1e3:.1f} ({ts['min_s'] * 1e3:.1f}-"
            f"{ts['max_s'] * 1e3:.1f}) | {ts['samples_per_s']:.1f} | {gib(ts['peak_memory_gib'])} "
            f"| {r['infer_image_b1']['fps']:.1f} / {r[f'infer_image_b{bn}']['fps']:.1f} "
            f"| {r['infer_point_b1']['fps']:.1f} / {r[f'infer_point_b{bn}']['fps']:.1f} "
            f"| {r['infer_pair_b1_fps']:.1f} | {gib(r[f'infer_point_b{bn}']['peak_memory_gib'])} |")
    lines += ["", "Pair FPS = 1 / (1/FPS_image + 1/FPS_point) at batch 1; the paper's Tab. 6: 24.15 FPS "
              "(RTX 4090). Random inputs; grouping not timed.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny preset, CPU, one step: checks that it runs")
    ap.add_argument("--device", default=None, help="default: cuda when available (required unless --smoke)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    ap.add_argument("--tokens", type=int, nargs="+", default=None, help="point-token counts (default 3072 4096)")
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--infer-batch", type=int, default=16)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--steps", type=int, default=10)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.smoke:
        preset, tokens = "tiny", args.tokens or [64, 96]
        device = torch.device(args.device or "cpu")
        args.warmup, args.steps, args.infer_batch = 1, 2, 2
    else:
        preset, tokens = "paper", args.tokens or [3072, 4096]
        if args.device is None and not torch.cuda.is_available():
            ap.error("no CUDA device: this benchmark is for a GPU (use --smoke to check it on the CPU, "
                     "or --device cpu to run the paper preset on the CPU anyway)")
        device = torch.device(args.device or "cuda")
    t0 = time.perf_counter()
    runs = []
    for g in tokens:
        for precision in args.precisions:
            log.info("point_tokens=%d %s ...", g, precision)
            r = bench_config(preset=preset, tokens=g, precision=precision, device=device, batch=args.batch,
                             infer_batch=args.infer_batch, warmup=args.warmup, steps=args.steps)
            ts = r["train_step"]
            log.info("  train step %.1f ms (median), image %.1f FPS, point %.1f FPS, pair %.1f FPS (batch 1)",
                     ts["median_s"] * 1e3, r["infer_image_b1"]["fps"], r["infer_point_b1"]["fps"],
                     r["infer_pair_b1_fps"])
            runs.append(r)
    results = {"preset": preset, "environment": environment(device), "infer_batch": args.infer_batch,
               "command": "benchmarks/gpu.sh" + (" --smoke" if args.smoke else ""), "runs": runs,
               "total_s": time.perf_counter() - t0}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write(args.out / "gpu_bench.json", json.dumps(results, indent=2) + "\n")
    atomic_write(args.out / "gpu_bench.md", markdown(results))
    log.info("wrote %s and %s (%.0f s)", args.out / "gpu_bench.json", args.out / "gpu_bench.md", results["total_s"])
    return results


if __name__ == "__main__":
    main()
