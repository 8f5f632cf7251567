"""Provenance of a run's numerics: threads (torch, BLAS/OpenMP), device and precision.

The same config gives different numbers under different thread counts (float reductions are
reordered; measured: test AP 0.881 with 1 torch thread and 0.732 with 2), so every run records
what it ran under as tags, and `train.threads` pins the count when a config sets it.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from threadpoolctl import threadpool_info, threadpool_limits

from orchestrator import tags

THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def apply_threads(threads: int | None) -> None:
    """Pin torch's intra-op threads and every loaded BLAS/OpenMP pool to `threads` (None: leave as is)."""
    if threads is None:
        return
    torch.set_num_threads(threads)
    threadpool_limits(limits=threads)  # applies now, process-wide (not used as a context manager)


def device_name(device: torch.device) -> str:
    """"cuda:0 (NVIDIA H100 ...)" or "cpu (<model name from /proc/cpuinfo>)": what results depend on."""
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"cpu ({line.split(':', 1)[1].strip()})"
    except OSError:
        pass
    return "cpu"


def numerics_tags(*, device: torch.device, precision: str) -> dict[str, str]:
    """The tags every run carries (names in orchestrator.tags; the report compares them across seeds)."""
    pools = sorted(f"{p.get('user_api')}:{p.get('internal_api')}={p.get('num_threads')}" for p in threadpool_info())
    return {
        tags.TORCH_THREADS: str(torch.get_num_threads()),
        tags.TORCH_INTEROP_THREADS: str(torch.get_num_interop_threads()),
        tags.BLAS_THREADS: ";".join(pools) or "none",
        tags.THREAD_ENV: " ".join(f"{v}={os.environ.get(v, '-')}" for v in THREAD_ENV_VARS),
        tags.DEVICE: device_name(device),
        tags.PRECISION: precision,
    }
