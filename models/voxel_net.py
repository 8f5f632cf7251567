"""Pieces the two voxel baselines of KITTI Tab. 3 share (METHOD.md section 9): GeM pooling, the
hard-voxel encoder, batching clouds into `SparseVoxels`, and the sparse conv + BN + ReLU stacks."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from models.saliency import TowerOutput
from models.sparse import SparseBNReLU, SparseConv3d, SparseVoxels, SubMConv3d
from models.transformer import TowerFeatures
from models.voxels import grid_shape, voxelize


class GeM(nn.Module):
    """Generalised mean over dim 1 of (B, N, C) with a mask: (mean_i max(x_i, eps)^p)^(1/p), p learned."""

    def __init__(self, *, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.eps = eps

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        powered = x.clamp_min(self.eps).pow(self.p)
        if mask is None:
            mean = powered.mean(dim=1)
        else:
            w = mask.to(x.dtype).unsqueeze(-1)
            mean = (powered * w).sum(dim=1) / w.sum(dim=1).clamp_min(1.0)
        return mean.clamp_min(self.eps).pow(1.0 / self.p)


class GeMLinearHead(nn.Module):
    """GeM over the local features, then Linear dim -> out_dim (with bias); not L2-normalised."""

    def __init__(self, *, dim: int, out_dim: int) -> None:
        super().__init__()
        self.gem = GeM()
        self.fc = nn.Linear(dim, out_dim)
        self.out_dim = out_dim
        self.aggregate_cls = False

    def forward(self, feats: TowerFeatures) -> TowerOutput:
        mask = getattr(feats, "pool_mask", None)
        tokens = feats.tokens
        assignment = torch.ones(*tokens.shape[:2], 1, dtype=tokens.dtype, device=tokens.device)
        return TowerOutput(descriptor=self.fc(self.gem(tokens, mask)), tokens=tokens, saliency=None,
                           assignment=assignment, grid=feats.grid)


class VoxelEncoder(nn.Module):
    """Per point (xyz, offset to its voxel centre) -> Linear (no bias) + BN + ReLU, the voxel's max
    concatenated to every point between layers, the max of the last layer as the voxel feature."""

    def __init__(self, *, widths: Sequence[int]) -> None:
        super().__init__()
        dims = [6] + [2 * w for w in widths[:-1]]
        self.linears = nn.ModuleList(nn.Linear(a, b, bias=False) for a, b in zip(dims, widths, strict=True))
        self.bns = nn.ModuleList(nn.BatchNorm1d(w, eps=1e-3, momentum=0.01) for w in widths)
        self.out_channels = widths[-1]

    def forward(self, point_feats: Tensor, voxel_of: Tensor, voxels: int) -> Tensor:
        x = point_feats
        for i, (lin, bn) in enumerate(zip(self.linears, self.bns, strict=True)):
            x = torch.relu(bn(lin(x)))
            vmax = x.new_full((voxels, x.shape[1]), float("-inf")).scatter_reduce(
                0, voxel_of.unsqueeze(1).expand_as(x), x, reduce="amax", include_self=True)
            if i < len(self.linears) - 1:
                x = torch.cat([x, vmax[voxel_of]], dim=1)
        return vmax


@dataclass
class VoxelBatch:
    voxels: SparseVoxels  # encoder input sites (batch, z, y, x) and their features
    centres: Tensor  # (V, 3) voxel centres in metres


def encode_clouds(clouds: Tensor, *, encoder: VoxelEncoder, voxel_size: tuple[float, float, float],
                  point_range: tuple[float, ...], max_points: int, max_voxels: int) -> VoxelBatch:
    """(B, N, 3) clouds -> voxelised per sample, encoded, as one sparse batch."""
    feats, coords, centres, voxel_of, offset = [], [], [], [], 0
    for b, cloud in enumerate(clouds):
        v = voxelize(cloud, voxel_size=voxel_size, point_range=point_range, max_points=max_points,
                     max_voxels=max_voxels)
        feats.append(torch.cat([v.points, v.points - v.centres[v.voxel_of]], dim=1))
        voxel_of.append(v.voxel_of + offset)
        coords.append(torch.cat([torch.full((len(v.coords), 1), b, dtype=torch.long, device=clouds.device),
                                 v.coords], dim=1))
        centres.append(v.centres)
        offset += len(v.coords)
    vox_feats = encoder(torch.cat(feats), torch.cat(voxel_of), offset)
    shape = grid_shape(voxel_size=voxel_size, point_range=point_range)
    sparse = SparseVoxels(features=vox_feats, coords=torch.cat(coords), shape=shape, batch_size=len(clouds))
    return VoxelBatch(voxels=sparse, centres=torch.cat(centres))


def subm(c_in: int, c_out: int) -> SparseBNReLU:
    return SparseBNReLU(SubMConv3d(in_channels=c_in, out_channels=c_out, kernel_size=3))


def strided(c_in: int, c_out: int, *, stride: int | tuple[int, int, int] = 2, kernel: int | tuple[int, ...] = 3,
            padding: int | tuple[int, ...] = 1) -> SparseBNReLU:
    return SparseBNReLU(SparseConv3d(in_channels=c_in, out_channels=c_out, kernel_size=kernel, stride=stride,
                                     padding=padding))


def pad_per_sample(features: Tensor, batch: Tensor, batch_size: int) -> tuple[Tensor, Tensor]:
    """(N, C) features of a sparse batch -> (B, max_n, C) zero-padded and the (B, max_n) mask of real rows."""
    counts = torch.bincount(batch, minlength=batch_size)
    width = int(counts.max()) if len(batch) else 0
    order = torch.argsort(batch, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(len(batch), device=batch.device) - starts[batch[order]]
    out = features.new_zeros(batch_size, max(width, 1), features.shape[1])
    mask = torch.zeros(batch_size, max(width, 1), dtype=torch.bool, device=features.device)
    out = out.index_put((batch[order], slot), features[order])
    mask[batch[order], slot] = True
    return out, mask
