"""What `train.precision` means on this machine, decided without importing torch.

`train.precision: auto` trains in bf16 where that was measured faster (a GPU with bf16 support, a
CPU with native bf16 units) and in fp32 elsewhere, so one config trains in different arithmetic on
different machines and gives different numbers. A run records the precision it trained in (the
tag `i2ploc.precision`); the launcher, the queue and the report compare it with what the config
resolves to here (orchestrator.data.lineage.CurrentDigests) and never count a bf16 run as done
for a config that trains in fp32 here, nor the other way round. They run in processes that do
not import torch (the launcher must not initialise CUDA before it spawns its workers), hence this
module; orchestrator.train.precision applies the same rule to the device a run is bound to.
"""

from __future__ import annotations

import functools
import logging
import os
import subprocess
import sys
from pathlib import Path

log = logging.getLogger(__name__)

PRECISIONS = ("fp32", "bf16")  # what a run can have trained in (the resolved value of train.precision)


def cpu_has_native_bf16() -> bool:
    """Whether the CPU has native bf16 matrix units (AMX-BF16 or AVX512-BF16).

    Rule (benchmarks/bench_precision.py): bf16 pays only there; without them PyTorch emulates
    bf16 and a step is slower.
    """
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " amx_bf16" in flags or " avx512_bf16" in flags


def visible_gpus() -> int:
    """GPUs a run started here would see by default (CUDA_VISIBLE_DEVICES, else the driver's list)."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        return len([d for d in visible.split(",") if d.strip()])
    try:
        return len(list(Path("/proc/driver/nvidia/gpus").iterdir()))
    except OSError:
        return 0


@functools.cache
def gpu_supports_bf16() -> bool | None:
    """torch's answer for the default GPU; None when it cannot be had.

    Asked in a child process unless torch is loaded already: CUDA initialised in a launcher would
    hold memory on the GPU for its whole life.
    """
    if "torch" in sys.modules:
        import torch

        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    code = "import torch; print(int(torch.cuda.is_available() and torch.cuda.is_bf16_supported()))"
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
        return out.stdout.strip().endswith("1")
    except (OSError, subprocess.SubprocessError) as err:
        log.warning("cannot tell whether the GPU supports bf16 (%s): runs of train.precision=auto count "
                    "whatever precision they recorded", err)
        return None


def device_kind(device_tag: str | None) -> str | None:
    """"cuda" / "cpu" from a run's device tag ("cuda:0 (NVIDIA H100 ...)", "cpu (AMD EPYC ...)"); None if unknown."""
    tag = (device_tag or "").strip().lower()
    for kind in ("cuda", "cpu"):
        if tag.startswith(kind):
            return kind
    return None


def resolved_precision(setting: str, *, device: str | None = None) -> str | None:
    """What a config's `train.precision` trains in here on a device of kind `device` ("cpu" /
    "cuda"; None: this machine's default, a GPU if any, else the CPU); None when that cannot be
    told, e.g. a GPU asked about on a machine without one (then any recorded precision is accepted).

    The kind is the one a run recorded, so a run on the CPU of a GPU machine (`--devices cpu`) is
    judged by this CPU, and a report on a login node without GPUs accepts what the GPU runs recorded.
    """
    if setting != "auto":
        return setting
    gpu = device == "cuda" or (device is None and visible_gpus() > 0)
    if gpu:
        bf16 = gpu_supports_bf16() if visible_gpus() else None
        return None if bf16 is None else ("bf16" if bf16 else "fp32")
    return "bf16" if cpu_has_native_bf16() else "fp32"
