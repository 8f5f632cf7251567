"""Pretrained weights from local files: the one place a `model.pretrained` path is read.

models/ holds no file I/O: its `build_model` takes the state dict. This module reads the file
(torch.load with weights_only, nothing downloads) and hands the tensors over; `build_model` here
is what the orchestrator calls, so a config with `pretrained` set always starts from that file.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor

from models import i2ploc
from models.image_tower import CheckpointError, key_list


def read_checkpoint(path: str | Path) -> dict[str, Tensor]:
    """A state dict from a file (a plain state dict, or a dict holding one under "state_dict"/"model")."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"pretrained checkpoint {p}: file not found")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # any load failure means "not a checkpoint" to the user
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise CheckpointError(f"pretrained checkpoint {p}: not a torch checkpoint ({first[:160]})") from None
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"pretrained checkpoint {p}: expected a state dict, got {type(obj).__name__}")
    not_tensors = sorted(str(k) for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, Tensor))
    if not_tensors:
        raise CheckpointError(f"pretrained checkpoint {p}: entries that are not tensors: {key_list(not_tensors)}")
    return dict(obj)


def build_model(cfg: i2ploc.ModelConfig) -> i2ploc.SaliencyI2PLoc:
    """`models.i2ploc.build_model` with `cfg.pretrained` read first (a wrong path fails before the build)."""
    state = read_checkpoint(cfg.pretrained) if cfg.pretrained else None
    return i2ploc.build_model(cfg, pretrained=state)
