"""What a run records about its model at training time, so that readers never build one.

The report reads the parameter counts from these tags (a report imports no torch) and pairs two rows'
seeds only when their trainable parameter shapes agree (then a seed fixes initialisation and data order
in both rows). The runner sets them when it opens a run (`model_tags`).
"""

from __future__ import annotations

import hashlib

from orchestrator import tags as T
from orchestrator.config import RunConfig


def model_tags(cfg: RunConfig) -> dict[str, str]:
    """Trainable / total parameter counts and a digest of the trainable parameters' names and shapes.

    Built on torch's meta device: no memory, no weights loaded (pretrained weights do not change shapes)."""
    import torch

    from models.i2ploc import build_model

    with torch.device("meta"):
        model = build_model(cfg.model.model_copy(update={"pretrained": None}))
    params = list(model.named_parameters())
    trainable = sorted((name, tuple(p.shape)) for name, p in params if p.requires_grad)
    return {T.PARAMS_TRAINABLE: str(sum(p.numel() for _, p in params if p.requires_grad)),
            T.PARAMS_TOTAL: str(sum(p.numel() for _, p in params)),
            T.PARAM_SHAPES: hashlib.sha256(repr(trainable).encode()).hexdigest()[:16]}
