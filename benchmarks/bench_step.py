"""One training step at "bench-cpu", this tree's models against a baseline commit's, interleaved.

    git worktree add --detach /tmp/base <commit before the change>
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_step.py --base /tmp/base [--steps 7] [--profile]
        [--precision bf16] [--compile] [--config tiny] [--only baseline|"this tree"]

bench-cpu (issue 15): panorama 128x256, ViT-S/16 (12 blocks, last 4 trainable), 4096 points ->
512 FPS groups x 32, point transformer 12 x 384 x 3 heads, NetVLAD-Loupe K = 64 -> 256,
InfoNCE + relation losses (the default loss), batch 4, one SGD step; the grouping (the data
path's open3d FPS + KD-tree kNN) is inside the timed step. `--config tiny`: the tiny preset's
model at its training batch (16) and point count (2048), for torch.compile's compile time.

The baseline's forward is what 923df92's loop ran: `model(...)` under plain autocast. This
tree's goes through the loop's own `TrainForward` (bf16: one bf16 copy of the frozen weights
instead of autocast's per-step casts; `--compile`: torch.compile, whose first call, the
compilation, is reported apart and never timed as a step).

Both variants live in this one process: the baseline's `models` package is imported from the
worktree first and re-registered under another name, so the two alternate step by step (the
order flips every round) and see the same machine load. Both are seeded alike, so they start
from the same weights and the first step's losses must agree (printed as a check).
Prints Markdown for BENCHMARKS.md: min / median / max per variant, the ratio, the load
average, achieved GFLOP/s (torch.utils.flop_counter) against a measured matmul peak, and with
--profile a torch.profiler table per variant.
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from models.config import MODEL_PRESETS  # noqa: E402
from orchestrator.data.grouping import group_batch  # noqa: E402
from orchestrator.train.precision import TrainForward, autocast  # noqa: E402

# name: (model overrides on the paper preset, batch, points per cloud)
CONFIGS = {
    "bench-cpu": (dict(image_size=(128, 256), point_tokens=512, group_size=32), 4, 4096),
    "tiny": (MODEL_PRESETS["tiny"], 16, 2048),
}
CPU = torch.device("cpu")
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def load_models(root: Path | None) -> dict[str, ModuleType]:
    """models.config / models.i2ploc / models.losses of `root` (None: this tree), under private names."""
    saved = {k: sys.modules.pop(k) for k in list(sys.modules) if k == "models" or k.startswith("models.")}
    if root is not None:
        sys.path.insert(0, str(root))
    try:
        mods = {name: importlib.import_module(f"models.{name}") for name in ("config", "i2ploc", "losses")}
    finally:
        if root is not None:
            sys.path.remove(str(root))
        # Forget the names, keep the module objects: their own imports are bound already.
        for k in [k for k in sys.modules if k == "models" or k.startswith("models.")]:
            del sys.modules[k]
        sys.modules.update(saved)
    return mods


def street_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    ground = np.c_[rng.uniform(-40, 40, (n // 2, 2)), rng.normal(0, 0.05, n // 2)]
    m = n - n // 2
    walls = np.c_[rng.uniform(-40, 40, m), np.where(rng.random(m) < 0.5, -8.0, 8.0), rng.uniform(0, 10, m)]
    return np.r_[ground, walls].astype(np.float32)


class Variant:
    def __init__(self, name: str, mods: dict[str, ModuleType], precision: str, *, overrides: dict,
                 train_forward: bool, compile: bool = False) -> None:
        self.name = name
        fields = mods["config"].ModelConfig.model_fields  # an older tree lacks the baselines' keys
        cfg = mods["config"].ModelConfig(**{k: v for k, v in overrides.items() if k in fields})
        torch.manual_seed(0)
        self.model = mods["i2ploc"].build_model(cfg).train()
        if train_forward:
            self.forward = TrainForward(self.model, device=CPU, precision=precision, compile=compile)
        else:
            def plain(*inputs: torch.Tensor) -> object:
                with autocast(CPU, precision):
                    return self.model(*inputs)
            self.forward = plain
        self.loss = mods["losses"].build_loss(mods["config"].LossConfig())
        params = [p for ps in self.model.parameter_groups().values() for p in ps]
        self.opt = torch.optim.SGD(params, lr=1e-4, momentum=0.9)
        self.cfg = cfg
        self.precision = precision

    def step(self, image: torch.Tensor, points: np.ndarray) -> float:
        """One full training step; returns the loss."""
        neigh, centers = group_batch(points, num_groups=self.cfg.point_tokens, group_size=self.cfg.group_size)
        self.opt.zero_grad(set_to_none=True)
        img, pc = self.forward(image, torch.from_numpy(neigh), torch.from_numpy(centers))
        total = self.loss(img.descriptor.float(), pc.descriptor.float())["total"]
        total.backward()
        self.opt.step()
        return float(total.detach())


def matmul_peak(dtype: torch.dtype, *, n: int = 2048, repeats: int = 5,
                clock: Callable[[], float] = time.perf_counter) -> float:
    """Best-of-`repeats` GFLOP/s of an n x n x n torch.mm at the current thread count."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    torch.mm(a, b)
    best = 0.0
    for _ in range(repeats):
        t0 = clock()
        torch.mm(a, b)
        best = max(best, 2 * n**3 / (clock() - t0) / 1e9)
    return best


def step_flops(variant: Variant, image: torch.Tensor, points: np.ndarray) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        variant.step(image, points)
    return float(counter.get_total_flops())


def profile_table(fn: Callable[[], object], *, rows: int = 18) -> str:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", type=Path, required=True, help="worktree of the baseline commit")
    parser.add_argument("--steps", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    parser.add_argument("--base-precision", choices=("fp32", "bf16"), default=None,
                        help="the baseline's precision (default: --precision); fp32 with --precision bf16 "
                             "gives issue 15's item-2 ratio, this tree's bf16 step against the baseline's fp32 one")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--compile", action="store_true", help="torch.compile this tree's forward")
    parser.add_argument("--config", choices=tuple(CONFIGS), default="bench-cpu")
    parser.add_argument("--only", choices=("baseline", "this tree"), default=None,
                        help="build and time one variant alone in this process (no interleaving, no ratio): "
                             "two runs show whether sharing a process changes either variant's speed")
    parser.add_argument("--clock", choices=tuple(CLOCKS), default="wall",
                        help="wall: elapsed time; cpu: this process's CPU time (steadier on a shared machine, "
                             "with --threads 1)")
    args = parser.parse_args()
    clock = CLOCKS[args.clock]
    torch.set_num_threads(args.threads)
    overrides, batch, num_points = CONFIGS[args.config]

    base_precision = args.base_precision or args.precision
    variants = []
    if args.only in (None, "baseline"):
        variants.append(Variant("baseline", load_models(args.base.resolve()), base_precision, overrides=overrides,
                                train_forward=False))
    if args.only in (None, "this tree"):
        variants.append(Variant("this tree", load_models(None), args.precision, overrides=overrides,
                                train_forward=True, compile=args.compile))
    g = torch.Generator().manual_seed(0)
    image = torch.randn(batch, 3, *overrides.get("image_size", (512, 1024)), generator=g)
    rng = np.random.default_rng(0)
    points = np.stack([street_cloud(rng, num_points) for _ in range(batch)])
    compile_s, first_loss = None, {}
    if args.compile:  # the compilation: this tree's first step, not timed as a step
        t0 = time.perf_counter()
        first_loss["this tree"] = variants[-1].step(image, points)
        compile_s = time.perf_counter() - t0

    times: dict[str, list[float]] = {v.name: [] for v in variants}
    faults: dict[str, list[int]] = {v.name: [] for v in variants}  # minor page faults per timed step
    loads = [os.getloadavg()[0]]
    for i in range(args.warmup + args.steps):
        for v in variants if i % 2 == 0 else variants[::-1]:
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t0 = clock()
            loss = v.step(image, points)
            dt = clock() - t0
            first_loss.setdefault(v.name, loss)
            if i >= args.warmup:
                times[v.name].append(dt)
                faults[v.name].append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
        loads.append(os.getloadavg()[0])

    flops = step_flops(variants[-1], image, points)
    peak_fp32 = matmul_peak(torch.float32, clock=clock)  # on the steps' clock
    peak_bf16 = matmul_peak(torch.bfloat16, clock=clock)
    base_med = statistics.median(times["baseline"]) if "baseline" in times else None
    print(f"{args.config} training step ({args.clock} time), baseline {base_precision}, this tree {args.precision}"
          f"{f', {args.only} alone' if args.only else ''}"
          f"{', this tree compiled' if args.compile else ''}, "
          f"batch {batch}, {args.threads} threads, torch {torch.__version__}, "
          f"{platform.processor() or platform.machine()}; load average (1 min) during the rounds "
          f"{min(loads):.1f}-{max(loads):.1f}")
    print("first-step loss: " + ", ".join(f"{name} {loss:.6f}" for name, loss in first_loss.items()))
    if compile_s is not None:
        print(f"torch.compile: the first step of this tree (compilation included) took {compile_s:.1f} s")
    print()
    print("| variant | min s | median s | max s | median vs baseline | minor page faults per step (median) |")
    print("|---|---|---|---|---|---|")
    for v in variants:
        t = times[v.name]
        ratio = f"{statistics.median(t) / base_med:.2f}x" if base_med else "-"
        print(f"| {v.name} | {min(t):.2f} | {statistics.median(t):.2f} | {max(t):.2f} | {ratio} | "
              f"{statistics.median(faults[v.name]):.0f} |")
    last = variants[-1]
    med = statistics.median(times[last.name])
    print(f"\nFLOPs per step ({last.name}, torch.utils.flop_counter): {flops / 1e9:.0f} GFLOP; achieved "
          f"{flops / med / 1e9:.0f} GFLOP/s at the median; matmul peak (2048^3 mm, best of 5) "
          f"fp32 {peak_fp32:.0f} GFLOP/s, bf16 {peak_bf16:.0f} GFLOP/s -> "
          f"{100 * flops / med / 1e9 / (peak_fp32 if last.precision == 'fp32' else peak_bf16):.0f}% of the "
          f"{last.precision} peak")
    if args.profile:
        for v in variants:
            print(f"\n### torch.profiler, one step, {v.name}\n\n```")
            print(profile_table(lambda v=v: v.step(image, points)))
            print("```")


if __name__ == "__main__":
    main()
