"""Checkpoint I/O of a run: last.pt (to resume) and best.pt (the selected model), weights_only-safe.

Checkpoints are untrusted input: they are read with `torch.load(weights_only=True)`, so they hold
only tensors and plain types, RNG states included (`rng_state` / `set_rng_state`).

Durability: a checkpoint is written to a temp file, fsynced, then renamed over the old one, and
the resumable `last.pt` keeps its predecessor as `last.prev.pt`. A torn `last.pt` (a crash of the
machine between the rename and the data reaching the disk, a copy cut short, a full disk under a
careless tool) is therefore never the only copy: `load_resumable` falls back to the previous one,
or to a fresh start, and says which in the log.
"""

from __future__ import annotations

import logging
import os
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from orchestrator.util import atomic_write, fsync_folder

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "i2ploc-checkpoint/1"
LAST, PREVIOUS = "last.pt", "last.prev.pt"


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (e.g. the disk is full); the previous one is untouched."""


def save_atomic(obj: Mapping[str, Any], path: Path) -> None:
    """torch.save through a temp file in the same folder, fsynced, then renamed: a crash never
    leaves half a file, and a full disk leaves the old file as it was (CheckpointWriteError)."""
    def write(fh: Any) -> None:
        torch.save(dict(obj), fh)
        fh.flush()
        os.fsync(fh.fileno())

    try:
        atomic_write(path, write)
    except OSError as err:
        raise CheckpointWriteError(err.errno, f"could not write checkpoint {path}: {err.strerror or err}") from err
    except RuntimeError as err:  # torch's zip writer wraps the OSError of a full disk
        raise CheckpointWriteError(None, f"could not write checkpoint {path}: {err}") from err
    fsync_folder(path.parent)  # the rename itself must reach the disk too


def save_resumable(obj: Mapping[str, Any], run_dir: Path) -> Path:
    """Write run_dir/last.pt, keeping the one before as last.prev.pt (see the module docstring)."""
    last, prev = run_dir / LAST, run_dir / PREVIOUS
    if last.is_file():
        tmp = run_dir / f".{PREVIOUS}.link"
        tmp.unlink(missing_ok=True)
        os.link(last, tmp)  # a second name for the current good file, then swapped in atomically
        os.replace(tmp, prev)
    save_atomic(obj, last)
    return last


def load_resumable(run_dir: Path) -> dict[str, Any] | None:
    """The newest readable resumable checkpoint of a run folder: last.pt, else last.prev.pt (logged),
    else None (a fresh start, logged when there were files). Never raises on a torn file."""
    tried = []
    for name in (LAST, PREVIOUS):
        path = run_dir / name
        if not path.is_file():
            continue
        try:
            ckpt = load_checkpoint(path)
        except Exception as err:  # torn zip, wrong format, truncated pickle
            tried.append(f"{path} ({type(err).__name__}: {str(err).splitlines()[0][:120]})")
            continue
        if tried:
            log.warning("checkpoint %s is unreadable; resuming from the previous one, %s (epoch %s)",
                        tried[0], path, ckpt.get("epoch"))
        return ckpt
    if tried:
        log.warning("no readable checkpoint in %s (%s): the run starts again from scratch", run_dir, "; ".join(tried))
    return None


def load_checkpoint(path: Path) -> dict[str, Any]:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not an i2ploc checkpoint (format {ckpt.get('format') if isinstance(ckpt, dict) else None!r})")
    return ckpt


def load_weights(path: Path) -> dict[str, Any]:
    """best.pt (model weights, epoch, metrics), weights_only."""
    return torch.load(path, map_location="cpu", weights_only=True)


def read_run_id(run_dir: Path) -> str | None:
    """The MLflow run id stored in the run's resumable checkpoint (None when there is none, or none readable)."""
    ckpt = load_resumable(run_dir)
    return (ckpt.get("mlflow_run_id") or None) if ckpt else None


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
