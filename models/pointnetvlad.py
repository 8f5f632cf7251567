"""PointNetVLAD point encoder of AE-Spherical (METHOD.md section 8).

points (B, N, 3) -> input STN (3 x 3, no BN) -> per-point convs 3 -> 64 -> 64 -> feature STN
(64 x 64, no BN) -> 64 -> 128 -> 1024 (BN + ReLU after each, BN only after the last) -> SE over
the 1024 channels -> per-point features (B, N, 1024) for NetVLAD-Loupe (`models.netvlad`).
Widths are arguments so that the tiny / small presets run on a CPU.

`PointNetVLADTower` has the interface of the SaliencyI2PLoc point tower: it takes the grouped
submap (neighbourhoods, centres) and uses the centres as its cloud (with `group_size = 1`
that is the FPS subsample of `point_tokens` points, 4096 as published); the neighbourhoods are
not read.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.netvlad import SEAttention
from models.saliency import TowerOutput, plain_netvlad_head
from models.transformer import TowerFeatures

PAPER_WIDTHS = (64, 64, 64, 128, 1024)  # per-point convs; the feature STN acts after the second
PAPER_STN_WIDTHS = (64, 128, 1024, 512, 256)  # three per-point convs, then two hidden Linears


class STN(nn.Module):
    """Predicts a k x k transform from (B, k, N) features: per-point convs, max over points, MLP.

    No BatchNorm (the baseline's `use_bn=False`). The last Linear starts at zero, so the
    transform starts as the identity and the encoder begins as a plain PointNet.
    """

    def __init__(self, *, k: int, widths: Sequence[int]) -> None:
        super().__init__()
        c1, c2, c3, f1, f2 = widths
        self.k = k
        self.convs = nn.ModuleList([nn.Conv1d(k, c1, 1), nn.Conv1d(c1, c2, 1), nn.Conv1d(c2, c3, 1)])
        self.fcs = nn.ModuleList([nn.Linear(c3, f1), nn.Linear(f1, f2)])
        self.out = nn.Linear(f2, k * k)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: Tensor) -> Tensor:
        for conv in self.convs:
            x = F.relu(conv(x))
        x = x.amax(dim=-1)  # (B, c3): symmetric over the points
        for fc in self.fcs:
            x = F.relu(fc(x))
        eye = torch.eye(self.k, dtype=x.dtype, device=x.device)
        return self.out(x).view(-1, self.k, self.k) + eye


class PointNetFeatures(nn.Module):
    """(B, N, 3) points -> (B, N, widths[-1]) per-point features (SE-weighted)."""

    def __init__(self, *, widths: Sequence[int] = PAPER_WIDTHS, stn_widths: Sequence[int] = PAPER_STN_WIDTHS,
                 se_reduction: int = 8) -> None:
        super().__init__()
        if len(widths) != 5 or len(stn_widths) != 5:
            raise ValueError(f"PointNetVLAD needs 5 conv widths and 5 STN widths, got {widths=} {stn_widths=}")
        self.input_stn = STN(k=3, widths=stn_widths)
        self.feature_stn = STN(k=widths[1], widths=stn_widths)
        chans = (3, *widths)
        self.convs = nn.ModuleList([nn.Conv1d(a, b, 1) for a, b in zip(chans[:-1], chans[1:], strict=True)])
        self.bns = nn.ModuleList([nn.BatchNorm1d(b) for b in widths])
        self.attention = SEAttention(channels=widths[-1], reduction=se_reduction)
        self.out_channels = widths[-1]

    def forward(self, points: Tensor) -> Tensor:
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got shape {tuple(points.shape)}")
        x = points.transpose(1, 2)  # (B, 3, N)
        x = self.input_stn(x).transpose(1, 2) @ x  # apply T^T to every point: (x^T T)^T
        last = len(self.convs) - 1
        for i, (conv, bn) in enumerate(zip(self.convs, self.bns, strict=True)):
            x = bn(conv(x))
            if i < last:
                x = F.relu(x)
            if i == 1:
                x = self.feature_stn(x).transpose(1, 2) @ x
        return self.attention(x).transpose(1, 2)  # (B, N, C)


class PointNetVLADTower(nn.Module):
    """PointNet features -> NetVLAD-Loupe (a `SaliencyHead` without scores) over the centres."""

    def __init__(self, *, widths: Sequence[int], stn_widths: Sequence[int], clusters: int, out_dim: int) -> None:
        super().__init__()
        self.features = PointNetFeatures(widths=widths, stn_widths=stn_widths)
        self.has_cls = False
        self.head = plain_netvlad_head(dim=self.features.out_channels, clusters=clusters, out_dim=out_dim,
                                       variant="loupe")

    def forward_features(self, neighborhoods: Tensor, centers: Tensor) -> TowerFeatures:
        return TowerFeatures(tokens=self.features(centers), scores=None, has_cls=False, grid=None)

    def forward_head(self, feats: TowerFeatures) -> TowerOutput:
        return self.head(feats)

    def forward(self, neighborhoods: Tensor, centers: Tensor) -> TowerOutput:
        return self.forward_head(self.forward_features(neighborhoods, centers))
