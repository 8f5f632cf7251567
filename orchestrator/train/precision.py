"""Where and in which arithmetic a run computes: the device, and fp32 or bf16 autocast ("auto" per device)."""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from typing import Any

import torch


def resolve_device(name: str | None) -> torch.device:
    """The named device, else the GPU when there is one, else the CPU."""
    if name:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def bf16_pays_on_cpu() -> bool:
    """Whether CPU bf16 autocast is the measured-faster choice on this CPU.

    Rule (benchmarks/bench_precision.py): bf16 pays only where the CPU has native bf16 matrix
    units (AMX-BF16 or AVX512-BF16); without them PyTorch emulates bf16 and a step is slower.
    """
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " amx_bf16" in flags or " avx512_bf16" in flags


def resolve_precision(precision: str, *, device: torch.device) -> str:
    """"auto" -> "bf16" on a GPU with bf16 support and on a CPU with native bf16 units, else "fp32"."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if bf16_pays_on_cpu() else "fp32"


def autocast(device: torch.device, precision: str) -> Any:
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return nullcontext()
