"""What a Slurm task learns from its environment (no Slurm command, no project import): its id and its GPUs.

Kept apart from orchestrator.slurm (which writes and submits job scripts and so reads storages) so
that the worker machinery can ask for the allocation's GPUs without importing that layer.
"""

from __future__ import annotations

import os
from collections.abc import Mapping


def job_id(env: Mapping[str, str] | None = None) -> str | None:
    """This task's Slurm id: `ARRAYJOB_TASK` for an array task, else the job id; None outside Slurm."""
    env = os.environ if env is None else env
    array, task = env.get("SLURM_ARRAY_JOB_ID"), env.get("SLURM_ARRAY_TASK_ID")
    if array and task:
        return f"{array}_{task}"
    return env.get("SLURM_JOB_ID") or None


def allocated_gpus(env: Mapping[str, str] | None = None) -> list[str] | None:
    """The GPUs Slurm gave this job step (SLURM_STEP_GPUS) or job (SLURM_JOB_GPUS), as the node's
    GPU indices; None outside Slurm or when it allocated none. Where Slurm also set
    CUDA_VISIBLE_DEVICES (its GPU plugin does, renumbered 0..n-1 under a device cgroup), that
    variable is the mask already in force."""
    env = os.environ if env is None else env
    if job_id(env) is None:
        return None
    for var in ("SLURM_STEP_GPUS", "SLURM_JOB_GPUS"):
        ids = [g.strip() for g in env.get(var, "").split(",") if g.strip()]
        if ids:
            return ids
    return None
