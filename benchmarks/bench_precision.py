"""fp32 vs bf16-autocast training-step time of the tiny and small presets on this machine's CPU (or GPU).

Random inputs of the preset's shapes (the step time does not depend on the data), a few warm-up
steps, then the median of N timed optimiser steps. The "auto" precision rule in
orchestrator/train/precision.py (bf16 on CPU only with native bf16 units) was decided from this script.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_precision.py [--steps 10] [--presets tiny small]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from models.i2ploc import build_model
from models.losses import build_loss
from orchestrator.config import resolve_config
from orchestrator.train import autocast, bf16_pays_on_cpu, build_optimizer


def step_times(*, preset: str, precision: str, steps: int, device: torch.device) -> list[float]:
    cfg = resolve_config(preset=preset)
    torch.manual_seed(0)
    model = build_model(cfg.model).to(device)
    loss_fn = build_loss(cfg.loss).to(device)
    opt, _ = build_optimizer(model=model, loss=loss_fn, train=cfg.train)
    b = cfg.train.batch_size
    h, w = cfg.model.image_size
    image = torch.randn(b, 3, h, w, device=device)
    neigh = torch.randn(b, cfg.model.point_tokens, cfg.model.group_size, 3, device=device) * 0.3
    centers = torch.randn(b, cfg.model.point_tokens, 3, device=device) * 10
    times = []
    for i in range(steps + 2):
        t0 = time.perf_counter()
        with autocast(device, precision):
            img, pc = model(image, neigh, centers)
        loss = loss_fn(img.descriptor.float(), pc.descriptor.float())["total"]
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i >= 2:  # the first steps allocate and pick kernels
            times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--presets", nargs="+", default=["tiny", "small"])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    device = torch.device(args.device)
    print(f"device {device}, torch threads {torch.get_num_threads()}, cpu capability "
          f"{torch.backends.cpu.get_cpu_capability()}, native bf16 units: {bf16_pays_on_cpu()}")
    for preset in args.presets:
        res = {p: statistics.median(step_times(preset=preset, precision=p, steps=args.steps, device=device))
               for p in ("fp32", "bf16")}
        print(f"{preset:6s} fp32 {res['fp32'] * 1000:8.1f} ms/step  bf16 {res['bf16'] * 1000:8.1f} ms/step  "
              f"speed-up {res['fp32'] / res['bf16']:.2f}x")


if __name__ == "__main__":
    main()
