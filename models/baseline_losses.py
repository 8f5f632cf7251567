"""Training losses of the paper's baselines (METHOD.md section 8), beside the InfoNCE forms.

- `ae_triplet_loss` (AE-Spherical): a batch of tuples (query, positive, negatives) per modality;
  ||img_q - pc_q|| + 0.1 T(img_q, img_pos, img_negs) + T(img_q, pc_pos, pc_negs)
  + T(pc_q, img_pos, img_negs) + 0.1 T(pc_q, pc_pos, pc_negs), where T is the triplet margin
  loss (L2 distance, margin sqrt(0.1)) summed over the negatives; every term is a batch mean.
- `clip_soft_loss` (LIP-Loc): symmetric cross-entropy of logits L C^T / T against the soft
  targets softmax((C C^T + L L^T) / 2 * T), with C the camera and L the LiDAR embeddings.

Both take the descriptors as the model gives them (not re-normalised, as published). For
AE-Spherical that is the NetVLAD output, which the project's NetVLAD L2-normalises; the released
baseline's scale may differ, so the margin sqrt(0.1) acts here on unit-length descriptors.
"""

from __future__ import annotations

import math

import torch.nn.functional as F
from torch import Tensor, nn

AE_MARGIN = math.sqrt(0.1)
AE_INTRA_WEIGHT = 0.1  # weight of the two intra-modal triplet terms


def _distance(a: Tensor, b: Tensor) -> Tensor:
    """L2 distance over the last dim; the root of a tiny floor keeps the gradient finite at a == b."""
    return ((a - b) ** 2).sum(dim=-1).clamp_min(1e-12).sqrt()


def triplet_term(*, anchor: Tensor, positive: Tensor, negatives: Tensor, margin: float) -> Tensor:
    """anchor, positive (B, D), negatives (B, M, D) -> mean_b sum_m max(0, d(a, p) - d(a, n_m) + margin)."""
    d_pos = _distance(anchor, positive).unsqueeze(1)  # (B, 1)
    d_neg = _distance(anchor.unsqueeze(1), negatives)  # (B, M)
    return F.relu(d_pos - d_neg + margin).sum(dim=1).mean()


def ae_triplet_loss(*, img: Tensor, pc: Tensor, margin: float = AE_MARGIN,
                    intra_weight: float = AE_INTRA_WEIGHT) -> dict[str, Tensor]:
    """img, pc (B, 2 + M, D): per tuple [query, positive, M negatives] -> the terms and their "total"."""
    if img.shape != pc.shape or img.ndim != 3 or img.shape[1] < 3:
        raise ValueError(f"img and pc must both be (B, 2 + negatives, D), got {tuple(img.shape)} and {tuple(pc.shape)}")
    iq, ip, ineg = img[:, 0], img[:, 1], img[:, 2:]
    pq, pp, pneg = pc[:, 0], pc[:, 1], pc[:, 2:]
    out = {
        "pair": _distance(iq, pq).mean(),
        "img_img": triplet_term(anchor=iq, positive=ip, negatives=ineg, margin=margin),
        "img_pc": triplet_term(anchor=iq, positive=pp, negatives=pneg, margin=margin),
        "pc_img": triplet_term(anchor=pq, positive=ip, negatives=ineg, margin=margin),
        "pc_pc": triplet_term(anchor=pq, positive=pp, negatives=pneg, margin=margin),
    }
    out["total"] = (out["pair"] + intra_weight * out["img_img"] + out["img_pc"] + out["pc_img"]
                    + intra_weight * out["pc_pc"])
    return out


def clip_soft_loss(*, img: Tensor, pc: Tensor, temperature: float = 1.0) -> dict[str, Tensor]:
    """img = C (B, D) camera, pc = L (B, D) LiDAR embeddings -> {"total", "lidar", "image"}.

    "lidar": rows of L C^T / T against rows of the targets; "image": the transposed problem.
    """
    if img.shape != pc.shape or img.ndim != 2:
        raise ValueError(f"img and pc must both be (B, D), got {tuple(img.shape)} and {tuple(pc.shape)}")
    logits = pc @ img.T / temperature  # (B, B): lidar i against camera j
    targets = F.softmax((img @ img.T + pc @ pc.T) / 2 * temperature, dim=-1)
    lidar = F.cross_entropy(logits, targets)
    image = F.cross_entropy(logits.T, targets.T)
    return {"total": (lidar + image) / 2, "lidar": lidar, "image": image}


class AETripletLoss(nn.Module):
    """`ae_triplet_loss` on flat (B * (2 + M), D) descriptors, tuples laid out one after another."""

    terms = ("total", "pair", "img_img", "img_pc", "pc_img", "pc_pc")
    log_temperature = None  # no temperature: what the training loop asks every loss

    def __init__(self, *, negatives: int, margin: float = AE_MARGIN) -> None:
        super().__init__()
        self.tuple_size, self.margin = 2 + negatives, margin

    def forward(self, img: Tensor, pc: Tensor) -> dict[str, Tensor]:
        if img.ndim != 2 or img.shape[0] % self.tuple_size:
            raise ValueError(f"descriptors must be (B * {self.tuple_size}, D), got {tuple(img.shape)}")
        shape = (-1, self.tuple_size, img.shape[-1])
        return ae_triplet_loss(img=img.reshape(shape), pc=pc.reshape(shape), margin=self.margin)


class ClipSoftLoss(nn.Module):
    terms = ("total", "lidar", "image")
    log_temperature = None  # T is fixed (1.0 as published), not learned

    def __init__(self, *, temperature: float = 1.0) -> None:
        super().__init__()
        self.temperature = temperature

    def forward(self, img: Tensor, pc: Tensor) -> dict[str, Tensor]:
        return clip_soft_loss(img=img, pc=pc, temperature=self.temperature)
