"""Saliency-weighted NetVLAD aggregation (METHOD.md section 3).

Two variants share one class because they differ only in three places (how soft-assignment
logits are conditioned, whether the projection has a bias, and what follows the projection):

- ``"netvlad"`` [paper]: logits ``w_k . f_i + b_k``; after intra-normalisation, flatten, L2,
  linear projection to ``out_dim``, L2.
- ``"loupe"`` [code] (NetVLAD-Loupe): logits ``w_k . f_i`` batch-normalised instead of a bias;
  projection without bias, then BatchNorm and context gating ``y * sigmoid(BN(W y))``, then L2.
  At dim 384, K 64, out 256 this has 6,407,296 parameters (the paper's 6.41 M).

The saliency weight of token i multiplies its soft assignment, so
``V(j, k) = sum_i weight_i * a_k(f_i) * (f_i(j) - c_k(j))``; ``weights=None`` is plain NetVLAD.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class _ContextGating(nn.Module):
    """``y * sigmoid(BN(W y))``: lets the network re-weight descriptor dimensions (Miech et al.)."""

    def __init__(self, *, dim: int) -> None:
        super().__init__()
        # No bias: the BatchNorm right after it has its own shift.
        self.fc = nn.Linear(dim, dim, bias=False)
        self.bn = nn.BatchNorm1d(dim)
        nn.init.normal_(self.fc.weight, std=1.0 / math.sqrt(dim))

    def forward(self, y: Tensor) -> Tensor:
        return y * torch.sigmoid(self.bn(self.fc(y)))


class NetVLAD(nn.Module):
    def __init__(
        self, *, dim: int, clusters: int, out_dim: int, variant: Literal["netvlad", "loupe"]
    ) -> None:
        super().__init__()
        if variant not in ("netvlad", "loupe"):
            raise ValueError(f"variant must be 'netvlad' or 'loupe', got {variant=}")
        if dim < 1 or clusters < 1 or out_dim < 1:
            raise ValueError(f"dim, clusters and out_dim must be >= 1, got {dim=} {clusters=} {out_dim=}")
        self.dim, self.clusters, self.out_dim, self.variant = dim, clusters, out_dim, variant
        loupe = variant == "loupe"

        # Soft-assignment: the loupe variant normalises logits with BN, which makes a bias redundant.
        self.assign = nn.Linear(dim, clusters, bias=not loupe)
        self.assign_bn = nn.BatchNorm1d(clusters) if loupe else None
        # Random centroids: no k-means initialisation, since nothing is read from disk here.
        self.centroids = nn.Parameter(torch.randn(clusters, dim) / math.sqrt(dim))
        # Loupe drops the bias because BN follows; the paper's plain linear keeps it.
        self.proj = nn.Linear(clusters * dim, out_dim, bias=not loupe)
        self.proj_bn = nn.BatchNorm1d(out_dim) if loupe else None
        self.gating = _ContextGating(dim=out_dim) if loupe else None

        nn.init.normal_(self.assign.weight, std=1.0 / math.sqrt(dim))
        if self.assign.bias is not None:
            nn.init.zeros_(self.assign.bias)

    def forward(self, tokens: Tensor, weights: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """tokens (B, N, D), weights (B, N) or None -> (descriptor (B, out_dim) L2-normalised,
        soft assignment (B, N, K))."""
        if tokens.ndim != 3 or tokens.shape[-1] != self.dim:
            raise ValueError(f"tokens must be (B, N, {self.dim}), got shape {tuple(tokens.shape)}")
        b, n, d = tokens.shape
        if weights is not None and weights.shape != (b, n):
            raise ValueError(f"weights must be ({b}, {n}), got shape {tuple(weights.shape)}")

        logits = self.assign(tokens)  # (B, N, K)
        if self.assign_bn is not None:
            # BN over the K logits, statistics pooled over every token of every sample.
            logits = self.assign_bn(logits.reshape(b * n, self.clusters)).reshape(b, n, self.clusters)
        assignment = logits.softmax(dim=-1)  # (B, N, K), sums to 1 over K

        # The saliency weight scales each token's assignment; skipping the product when absent
        # keeps weights=None bit-identical to weights of ones (x * 1.0 == x in IEEE arithmetic).
        a = assignment if weights is None else assignment * weights.unsqueeze(-1).to(assignment.dtype)

        # sum_i a_ik (f_i - c_k) = sum_i a_ik f_i - (sum_i a_ik) c_k
        vlad = torch.einsum("bnk,bnd->bkd", a, tokens)  # (B, K, D)
        vlad = vlad - a.sum(dim=1).unsqueeze(-1) * self.centroids.unsqueeze(0)
        vlad = F.normalize(vlad, dim=-1)  # intra-normalisation per cluster
        vlad = F.normalize(vlad.reshape(b, self.clusters * d), dim=-1)  # (B, K*D)

        y = self.proj(vlad)  # (B, out_dim)
        if self.proj_bn is not None:
            y = self.gating(self.proj_bn(y))
        return F.normalize(y, dim=-1), assignment


class SEAttention(nn.Module):
    """Squeeze-and-excitation over dim 1 of (B, C, ...): mean over the rest -> C/r -> C -> sigmoid scale.

    Both Linears are bias-free and start at N(0, 0.001), as in the released baseline: the gate
    starts at sigmoid(~0) = 0.5 for every channel, i.e. a uniform rescaling.
    """

    def __init__(self, *, channels: int, reduction: int) -> None:
        super().__init__()
        if channels < reduction or reduction < 1:
            raise ValueError(f"SE needs channels >= reduction >= 1, got {channels=} {reduction=}")
        self.squeeze = nn.Linear(channels, channels // reduction, bias=False)
        self.excite = nn.Linear(channels // reduction, channels, bias=False)
        for lin in (self.squeeze, self.excite):
            nn.init.normal_(lin.weight, std=0.001)

    def forward(self, x: Tensor) -> Tensor:
        pooled = x.flatten(2).mean(dim=-1)  # (B, C)
        gate = torch.sigmoid(self.excite(F.relu(self.squeeze(pooled))))
        return x * gate.view(*gate.shape, *([1] * (x.ndim - 2)))
