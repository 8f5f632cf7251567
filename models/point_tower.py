"""Point tower: mini-PointNet tokenizer, transformer and its head (METHOD.md section 2).

Its input is already grouped: FPS centres and their kNN neighbourhoods, computed by the data
path (`orchestrator.data.grouping`, inside the loader workers and cached on disk).
As in timm, `forward_features` gives the tokens (and saliency scores), `forward_head` the descriptor.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from timm.layers import trunc_normal_
from torch import Tensor, nn

from models.saliency import SaliencyHead, TowerOutput
from models.transformer import (
    AttentionKernel,
    ScoreMode,
    TowerFeatures,
    code_proxy_scores,
    init_transformer_weights,
    make_block,
    run_blocks,
)


class _MaxOverPoints(torch.autograd.Function):
    """`x.max(dim=1).values` of (G, k, C) with the same gradient, written by one flat index_put_.

    torch's max backward zero-fills the input's shape and scatters along dim 1, which on the CPU in
    bf16 copies the whole tensor twice; writing the G x C selected positions into a flat zero
    buffer gives bit for bit the same gradient (the same indices: ties go to the first point, as
    max's do) in about half the time there. In fp32/fp64 the built-in backward is as fast, so
    `max_over_points` keeps it (benchmarks/bench_step.py, BENCHMARKS.md).
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # noqa: ANN001
        values, index = x.max(dim=1)
        ctx.save_for_backward(index)
        ctx.in_shape = x.shape
        return values

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # noqa: ANN001
        (index,) = ctx.saved_tensors
        g, k, c = ctx.in_shape
        rows = torch.arange(g, device=index.device).view(g, 1) * k
        flat = (rows + index) * c + torch.arange(c, device=index.device).view(1, c)
        out = grad.new_zeros(g * k * c)
        out.index_put_((flat.reshape(-1),), grad.reshape(-1))
        return out.view(g, k, c)


def max_over_points(x: Tensor) -> Tensor:
    """Max over the points of each group: (G, k, C) -> (G, C), the gradient to the first maximum."""
    if x.dtype in (torch.bfloat16, torch.float16) and x.requires_grad and torch.is_grad_enabled():
        return _MaxOverPoints.apply(x)
    # max(dim) rather than amax: its backward routes the gradient through saved indices
    # instead of comparing against the full input again.
    return x.max(dim=1).values


class MiniPointNet(nn.Module):
    """Shared over groups: per point 3->w0 (BN, ReLU) ->w1, max, concat, ->w2 (BN, ReLU) ->w3, max, ->dim.

    Computed as GEMMs over the (B*G*k, C) rows of all points (channels last), not as Conv1d with
    kernel 1 over (B*G, C, k): the same arithmetic without the layout changes and the slow
    convolution backward. The weights keep the Conv1d layout (out, in, 1), so checkpoints and
    initial values are those of the convolution form.
    The concatenated layer [max, f] -> w2 is split as W_max . max + W_f . f: the max half is
    computed once per group instead of once per point (half that layer's multiply-adds).
    """

    def __init__(self, *, widths: tuple[int, int, int, int], dim: int, l2: bool) -> None:
        super().__init__()
        w0, w1, w2, w3 = widths
        self.first = nn.Sequential(
            nn.Conv1d(3, w0, 1), nn.BatchNorm1d(w0), nn.ReLU(inplace=True), nn.Conv1d(w0, w1, 1)
        )
        self.second = nn.Sequential(
            nn.Conv1d(2 * w1, w2, 1), nn.BatchNorm1d(w2), nn.ReLU(inplace=True), nn.Conv1d(w2, w3, 1)
        )
        self.proj = nn.Linear(w3, dim)
        self.l2 = l2  # [code] L2-normalise before and after the projection

    def forward(self, neighborhoods: Tensor) -> Tensor:
        b, g, k, _ = neighborhoods.shape
        conv0, bn0, _, conv1 = self.first
        conv2, bn1, _, conv3 = self.second
        w1 = conv1.out_channels
        rows = neighborhoods.reshape(b * g * k, 3)  # one row per point, groups contiguous
        h = F.relu(bn0(F.linear(rows, conv0.weight[..., 0], conv0.bias)), inplace=True)  # BN over all points
        f = F.linear(h, conv1.weight[..., 0], conv1.bias).view(b * g, k, w1)
        pooled = max_over_points(f)  # (B*G, w1)
        w_max, w_f = conv2.weight[:, :w1, 0], conv2.weight[:, w1:, 0]  # the concat order is [max, f]
        h = F.linear(f, w_f) + F.linear(pooled, w_max, conv2.bias).unsqueeze(1)  # (B*G, k, w2)
        h = F.relu(bn1(h.view(b * g * k, -1)), inplace=True)
        token = max_over_points(F.linear(h, conv3.weight[..., 0], conv3.bias).view(b * g, k, -1))  # (B*G, w3)
        if self.l2:
            token = F.normalize(token, dim=-1)
        token = self.proj(token)
        if self.l2:
            token = F.normalize(token, dim=-1)
        return token.reshape(b, g, -1)


class PointTower(nn.Module):
    def __init__(
        self,
        *,
        widths: tuple[int, int, int, int],
        tokenizer_l2: bool,
        dim: int,
        depth: int,
        heads: int,
        mlp_ratio: float,
        cls_token: bool,
        scores: ScoreMode,
        score_heads: Literal["mean", "sum"],
        score_weighting: Literal["normalized", "sigmoid"],
        aggregate_cls: bool,
        clusters: int,
        out_dim: int,
        aggregator: Literal["netvlad", "loupe"],
        attention: AttentionKernel = "auto",
    ) -> None:
        super().__init__()
        self.attention = attention
        self.scores = scores
        self.tokenizer = MiniPointNet(widths=widths, dim=dim, l2=tokenizer_l2)
        # [code] position of the group centre, added before every block.
        self.pos_mlp = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, dim))
        self.has_cls = cls_token
        if cls_token:  # [code] a class token with its own learned position; [paper] none
            self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
            self.cls_pos = nn.Parameter(torch.zeros(1, 1, dim))
        # Point-BERT style blocks: no qkv bias, torch's default LayerNorm eps.
        self.blocks = nn.ModuleList(
            make_block(dim=dim, heads=heads, mlp_ratio=mlp_ratio, qkv_bias=False, norm_eps=1e-5) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim)
        init_transformer_weights(self)
        if cls_token:
            trunc_normal_(self.cls_token, std=0.02)
            trunc_normal_(self.cls_pos, std=0.02)
        # Built after the transformer init: NetVLAD initialises its own layers.
        self.head = SaliencyHead(dim=dim, clusters=clusters, out_dim=out_dim, variant=aggregator, heads=score_heads,
                                 weighting=score_weighting, aggregate_cls=aggregate_cls, token_l2=False)

    def forward_features(self, neighborhoods: Tensor, centers: Tensor, *, scores: ScoreMode | None = None
                         ) -> TowerFeatures:
        """neighborhoods (B, G, k, 3) centred, centers (B, G, 3) -> final-norm tokens (CLS first when
        there is one) and, unless the score mode (default: the tower's own) is "none", saliency scores."""
        if neighborhoods.ndim != 4 or neighborhoods.shape[-1] != 3 or centers.shape != neighborhoods.shape[:2] + (3,):
            raise ValueError(
                f"expected neighborhoods (B, G, k, 3) and centers (B, G, 3), got {tuple(neighborhoods.shape)} "
                f"and {tuple(centers.shape)}"
            )
        x = self.tokenizer(neighborhoods)  # (B, G, D)
        pos = self.pos_mlp(centers)  # (B, G, D)
        if self.has_cls:
            b = x.shape[0]
            x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1)
            pos = torch.cat([self.cls_pos.expand(b, -1, -1), pos], dim=1)
        mode = self.scores if scores is None else scores
        x, s = run_blocks(self.blocks, x, pos=pos, scores=mode, has_cls=self.has_cls, attention=self.attention)
        x = self.norm(x)
        if mode == "code_proxy":  # [code] from the output tokens, without positions
            s = code_proxy_scores(self.blocks[-1], x, has_cls=self.has_cls)
        return TowerFeatures(tokens=x, scores=s, has_cls=self.has_cls, grid=None)

    def forward_head(self, feats: TowerFeatures) -> TowerOutput:
        return self.head(feats)

    def forward(self, neighborhoods: Tensor, centers: Tensor) -> TowerOutput:
        return self.forward_head(self.forward_features(neighborhoods, centers))
