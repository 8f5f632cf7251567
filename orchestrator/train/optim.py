"""Optimiser and learning-rate schedule of a run: one parameter group per tower (+ the aggregators)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from models.i2ploc import SaliencyI2PLoc
from models.losses import I2PLoss
from orchestrator.config import TrainConfig


def lr_at(*, step: int, base_lr: float, warmup_steps: int, total_steps: int, warmup_start_lr: float,
          min_lr: float) -> float:
    """Learning rate at optimiser step `step` (0-based): linear warm-up, then cosine to min_lr.

    Warm-up starts at min(warmup_start_lr, base_lr) so a group whose own rate is below the
    warm-up start (the paper's point tower, 1e-5 vs 5e-6 is fine, but e.g. 1e-6) never overshoots.
    """
    if step < warmup_steps:
        start = min(warmup_start_lr, base_lr)
        return start + (base_lr - start) * step / warmup_steps
    span = max(1, total_steps - warmup_steps)
    t = min(1.0, (step - warmup_steps) / span)
    floor = min(min_lr, base_lr)
    return floor + 0.5 * (base_lr - floor) * (1 + math.cos(math.pi * t))


@dataclass(frozen=True)
class GroupSpec:
    name: str
    lr: float
    weight_decay: float


def build_optimizer(*, model: SaliencyI2PLoc, loss: I2PLoss, train: TrainConfig
                    ) -> tuple[torch.optim.Optimizer, list[GroupSpec]]:
    """One parameter group per tower and one for the aggregators (+ the learnable temperature)."""
    groups = model.parameter_groups()
    specs = {
        "image": GroupSpec("image", train.lr_image, train.weight_decay),
        "point": GroupSpec("point", train.lr_point, train.weight_decay),
        "aggregator": GroupSpec("aggregator", train.lr_aggregator, train.weight_decay_aggregator),
        # The temperature is a scalar of the loss; decaying it towards 0 would sharpen the softmax
        # for no reason, so no weight decay. It learns at the aggregator rate.
        "temperature": GroupSpec("temperature", train.lr_aggregator, 0.0),
    }
    temp = [p for p in loss.parameters() if p.requires_grad]
    if temp:
        groups = {**groups, "temperature": temp}
    param_groups, used = [], []
    for name, params in groups.items():
        if not params:
            continue  # e.g. a fully frozen image tower
        spec = specs[name]
        param_groups.append({"params": params, "lr": spec.lr, "weight_decay": spec.weight_decay, "name": name})
        used.append(spec)
    if not param_groups:
        raise ValueError("the model has no trainable parameters")
    if train.optimizer == "sgd":
        opt: torch.optim.Optimizer = torch.optim.SGD(param_groups, lr=used[0].lr, momentum=train.momentum)
    else:
        opt = torch.optim.AdamW(param_groups, lr=used[0].lr)
    return opt, used
