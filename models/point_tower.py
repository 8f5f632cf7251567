"""Point tower: FPS + kNN grouping, mini-PointNet tokenizer, transformer (METHOD.md section 2).

Grouping is plain torch (no compiled extension), so it runs on CPU and GPU alike and is
deterministic: FPS starts at index 0 and argmax ties resolve to the lowest index.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from timm.layers import trunc_normal_
from torch import Tensor, nn

from models.image_tower import ScoreMode, TowerFeatures, init_transformer_weights, make_block, run_blocks


def farthest_point_sample(points: Tensor, *, num_samples: int) -> Tensor:
    """points (B, N, 3) -> indices (B, G) of farthest point sampling, starting at index 0."""
    b, n, _ = points.shape
    if not 1 <= num_samples <= n:
        raise ValueError(f"num_samples must be in [1, N={n}], got {num_samples=}")
    idx = torch.zeros(b, num_samples, dtype=torch.long, device=points.device)
    # Squared distance of each point to the nearest chosen centre so far.
    nearest = torch.full((b, n), float("inf"), dtype=points.dtype, device=points.device)
    batch = torch.arange(b, device=points.device)
    current = torch.zeros(b, dtype=torch.long, device=points.device)
    for i in range(num_samples):
        idx[:, i] = current
        centre = points[batch, current].unsqueeze(1)  # (B, 1, 3)
        nearest = torch.minimum(nearest, ((points - centre) ** 2).sum(-1))
        current = nearest.argmax(dim=1)  # first index among ties
    return idx


def knn_indices(points: Tensor, centre_idx: Tensor, *, k: int, chunk: int = 512) -> Tensor:
    """Exact k nearest neighbours of the chosen centres: (B, N, 3), (B, G) -> (B, G, k), nearest first.

    The centre itself is forced into its own group (first slot) even when duplicate points tie
    with it. Distances are computed in chunks of centres so that memory stays O(chunk * N).
    """
    b, n, _ = points.shape
    if not 1 <= k <= n:
        raise ValueError(f"group size k must be in [1, N={n}], got {k=}")
    batch = torch.arange(b, device=points.device).unsqueeze(1)
    out = []
    for start in range(0, centre_idx.shape[1], chunk):
        cid = centre_idx[:, start : start + chunk]  # (B, g)
        centres = points[batch, cid]  # (B, g, 3)
        # The mm-based cdist shortcut loses precision on near ties; exact kNN wants the direct form.
        d = torch.cdist(centres, points, compute_mode="donot_use_mm_for_euclid_dist")  # (B, g, N)
        d.scatter_(2, cid.unsqueeze(-1), -1.0)  # the centre wins every tie
        out.append(d.topk(k, dim=2, largest=False, sorted=True).indices)
    return torch.cat(out, dim=1)


def group_points(points: Tensor, *, num_groups: int, group_size: int) -> tuple[Tensor, Tensor]:
    """points (B, N, 3) -> (neighborhoods (B, G, k, 3) centred on their centre, centers (B, G, 3));
    FPS deterministic (starts at index 0), exact kNN, centre included."""
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, 3), got shape {tuple(points.shape)}")
    centre_idx = farthest_point_sample(points, num_samples=num_groups)
    neighbour_idx = knn_indices(points, centre_idx, k=group_size)  # (B, G, k)
    batch = torch.arange(points.shape[0], device=points.device).view(-1, 1, 1)
    centers = points[batch[:, :, 0], centre_idx]  # (B, G, 3)
    neighborhoods = points[batch, neighbour_idx] - centers.unsqueeze(2)  # (B, G, k, 3)
    return neighborhoods, centers


class MiniPointNet(nn.Module):
    """Shared over groups: per point 3->w0 (BN, ReLU) ->w1, max, concat, ->w2 (BN, ReLU) ->w3, max, ->dim."""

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
        x = neighborhoods.reshape(b * g, k, 3).transpose(1, 2)  # (B*G, 3, k)
        f = self.first(x)  # (B*G, w1, k)
        pooled = f.amax(dim=2, keepdim=True)
        f = self.second(torch.cat([pooled.expand(-1, -1, k), f], dim=1))  # (B*G, w3, k)
        token = f.amax(dim=2)  # (B*G, w3)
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
    ) -> None:
        super().__init__()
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

    def forward(self, neighborhoods: Tensor, centers: Tensor, *, scores: ScoreMode = "none") -> TowerFeatures:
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
        x, s = run_blocks(self.blocks, x, pos=pos, scores=scores, has_cls=self.has_cls)
        return TowerFeatures(tokens=self.norm(x), scores=s, has_cls=self.has_cls, grid=None)
