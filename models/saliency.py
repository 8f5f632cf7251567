"""Saliency-guided aggregation, the towers' head (METHOD.md section 3): scores -> weights -> NetVLAD.

`SaliencyHead` is what each tower's `forward_head` runs on the tower's `TowerFeatures`: it drops
the class token unless it is aggregated, optionally L2-normalises the tokens, turns the
last-block scores into per-token weights and aggregates with (weighted) NetVLAD.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.netvlad import NetVLAD
from models.transformer import TowerFeatures


@dataclass
class TowerOutput:
    descriptor: Tensor  # (B, D_g), L2-normalised
    tokens: Tensor  # (B, N, D) local features that were aggregated
    saliency: Tensor | None  # (B, N) weights used in NetVLAD (None when saliency is off)
    assignment: Tensor  # (B, N, K) NetVLAD soft assignment
    grid: tuple[int, int] | None  # (h, w) token grid of the image tower (None for points)


def saliency_weights(scores: Tensor, *, heads: Literal["mean", "sum"],
                     weighting: Literal["normalized", "sigmoid"]) -> Tensor:
    """Per-head last-block attention (B, heads, N) -> NetVLAD weights (B, N).

    "normalized": weights with mean 1 over the tokens, so uniform attention is plain NetVLAD
    exactly and only the relative attention matters. "sigmoid" [code]: sigmoid of the score.
    """
    s = scores.mean(dim=1) if heads == "mean" else scores.sum(dim=1)  # (B, N)
    if weighting == "normalized":
        # Attention is non-negative and sums to > 0 over tokens; the clamp only guards underflow.
        return s / s.mean(dim=-1, keepdim=True).clamp_min(torch.finfo(s.dtype).tiny)
    return torch.sigmoid(s)


class SaliencyHead(nn.Module):
    """Tokens (+ scores) of one tower -> its global descriptor. Parameters: those of `self.netvlad`."""

    def __init__(
        self,
        *,
        dim: int,
        clusters: int,
        out_dim: int,
        variant: Literal["netvlad", "loupe"],
        heads: Literal["mean", "sum"],
        weighting: Literal["normalized", "sigmoid"],
        aggregate_cls: bool,
        token_l2: bool,
    ) -> None:
        super().__init__()
        self.netvlad = NetVLAD(dim=dim, clusters=clusters, out_dim=out_dim, variant=variant)
        self.heads, self.weighting = heads, weighting
        self.aggregate_cls = aggregate_cls  # [code] keep the CLS token in the aggregated set
        self.token_l2 = token_l2  # [code] L2-normalise each token before aggregation (image tower)

    def forward(self, feats: TowerFeatures) -> TowerOutput:
        tokens, scores = feats.tokens, feats.scores
        if feats.has_cls and not self.aggregate_cls:
            tokens = tokens[:, 1:]
            scores = scores[..., 1:] if scores is not None else None
        if self.token_l2:
            tokens = F.normalize(tokens, dim=-1)
        weights = None
        if scores is not None:
            weights = saliency_weights(scores, heads=self.heads, weighting=self.weighting)
        descriptor, assignment = self.netvlad(tokens, weights)
        return TowerOutput(descriptor=descriptor, tokens=tokens, saliency=weights, assignment=assignment,
                           grid=feats.grid)


def plain_netvlad_head(*, dim: int, clusters: int, out_dim: int, variant: Literal["netvlad", "loupe"]) -> SaliencyHead:
    """NetVLAD over every token, unweighted: a `SaliencyHead` that never receives scores."""
    return SaliencyHead(dim=dim, clusters=clusters, out_dim=out_dim, variant=variant, heads="mean",
                        weighting="normalized", aggregate_cls=False, token_l2=False)
