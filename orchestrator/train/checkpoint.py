"""Checkpoint I/O of a run: last.pt (to resume) and best.pt (the selected model), weights_only-safe.

Checkpoints are untrusted input: they are read with `torch.load(weights_only=True)`, so they hold
only tensors and plain types, RNG states included (`rng_state` / `set_rng_state`).
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from orchestrator.util import atomic_write

CHECKPOINT_FORMAT = "i2ploc-checkpoint/1"


def save_atomic(obj: Mapping[str, Any], path: Path) -> None:
    """torch.save through a temp file in the same folder, then rename: a crash never leaves half a file."""
    atomic_write(path, lambda fh: torch.save(dict(obj), fh))


def load_checkpoint(path: Path) -> dict[str, Any]:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not an i2ploc checkpoint (format {ckpt.get('format') if isinstance(ckpt, dict) else None!r})")
    return ckpt


def load_weights(path: Path) -> dict[str, Any]:
    """best.pt (model weights, epoch, metrics), weights_only."""
    return torch.load(path, map_location="cpu", weights_only=True)


def read_run_id(run_dir: Path) -> str | None:
    """The MLflow run id stored in run_dir/last.pt (None when there is no checkpoint yet)."""
    path = run_dir / "last.pt"
    if not path.is_file():
        return None
    return load_checkpoint(path).get("mlflow_run_id") or None


# ------------------------------------------------------------------ RNG state (weights_only-safe)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """Every global RNG's state as tensors and plain types (loadable with weights_only=True)."""
    version, internal, gauss = random.getstate()
    np_state = np.random.get_state(legacy=False)
    out: dict[str, Any] = {
        "python_version": int(version),
        "python_state": torch.tensor(internal, dtype=torch.int64),
        "python_gauss": gauss,
        "numpy_key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
        "numpy_pos": int(np_state["state"]["pos"]),
        "numpy_has_gauss": int(np_state["has_gauss"]),
        "numpy_gauss": float(np_state["gauss"]),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def set_rng_state(state: Mapping[str, Any]) -> None:
    random.setstate((state["python_version"], tuple(int(x) for x in state["python_state"].tolist()),
                     state["python_gauss"]))
    np.random.set_state({
        "bit_generator": "MT19937",
        "state": {"key": state["numpy_key"].numpy().astype(np.uint32), "pos": state["numpy_pos"]},
        "has_gauss": state["numpy_has_gauss"], "gauss": state["numpy_gauss"],
    })
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
