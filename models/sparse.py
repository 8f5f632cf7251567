"""Sparse 3-D convolution in plain torch (CPU and GPU alike): submanifold and strided.

A `SparseVoxels` holds the active sites of a batch of voxel grids: features (N, C) and integer
coordinates (N, 4) as (batch, z, y, x) in a grid of `shape` (Z, Y, X). A convolution pairs each
output site with the input sites under each kernel tap by looking coordinates up in a sorted
table of linear keys (coordinate hashing by `torch.searchsorted`), gathers those inputs, multiplies
them by the tap's (C_in, C_out) weight and scatter-adds them into the outputs. Autograd goes
through the gather, the matmul and `index_add`, so no backward is written by hand.

- submanifold (`SubMConv3d`): the outputs are the input sites themselves (stride 1, "same"
  padding), so the active set never dilates;
- strided (`SparseConv3d`): the outputs are every site of the strided grid that some input
  reaches, exactly where a dense `conv3d` of the zero-filled grid can be non-zero.
Both agree with `torch.nn.functional.conv3d` on the densified grid at their output sites
(tests/models/test_sparse.py). Weights are stored (taps, C_in, C_out), taps in (dz, dy, dx)
order, no bias (a BatchNorm follows every such convolution in both KITTI baselines).

Why not PyPI's `spconv` (the VXP code's library): its 2.3.8 CPU wheel (cp311) installs and runs
SubMConv3d / SparseConv3d here on torch 2.14 (checked outside the project's venv), but its GPU
wheels stop at CUDA 12.6 (`spconv-cu126`; none for the cu130 torch of this project), and it adds
a compiled stack (cumm, pccm, ccimport) that one build per CUDA version must match. This module
runs the same on any device torch runs on, with identical numbers to dense conv3d.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class SparseVoxels:
    features: Tensor  # (N, C)
    coords: Tensor  # (N, 4) int64: batch, z, y, x
    shape: tuple[int, int, int]  # (Z, Y, X) of the grid
    batch_size: int

    def replace(self, features: Tensor) -> SparseVoxels:
        return SparseVoxels(features=features, coords=self.coords, shape=self.shape, batch_size=self.batch_size)

    def dense(self) -> Tensor:
        """(B, C, Z, Y, X), zeros at the inactive sites."""
        z, y, x = self.shape
        out = self.features.new_zeros(self.batch_size, z, y, x, self.features.shape[1])
        b, cz, cy, cx = self.coords.unbind(1)
        out = out.index_put((b, cz, cy, cx), self.features)
        return out.permute(0, 4, 1, 2, 3)


def _triple(v: int | Sequence[int]) -> tuple[int, int, int]:
    return (v, v, v) if isinstance(v, int) else tuple(int(a) for a in v)  # type: ignore[return-value]


def _keys(coords: Tensor, shape: tuple[int, int, int]) -> Tensor:
    z, y, x = shape
    return ((coords[:, 0] * z + coords[:, 1]) * y + coords[:, 2]) * x + coords[:, 3]


def _lookup(table_keys: Tensor, order: Tensor, query: Tensor) -> tuple[Tensor, Tensor]:
    """(found mask, row of each found query) in the table whose sorted keys are `table_keys`."""
    pos = torch.searchsorted(table_keys, query).clamp_max(max(len(table_keys) - 1, 0))
    found = table_keys[pos] == query if len(table_keys) else torch.zeros_like(query, dtype=torch.bool)
    return found, order[pos]


def output_shape(shape: tuple[int, int, int], *, kernel: tuple[int, int, int], stride: tuple[int, int, int],
                 padding: tuple[int, int, int]) -> tuple[int, int, int]:
    """The grid a strided convolution writes (dense conv3d's output size)."""
    return tuple((n + 2 * p - k) // s + 1 for n, k, s, p in zip(shape, kernel, stride, padding, strict=True))


def strided_sites(coords: Tensor, shape: tuple[int, int, int], *, kernel: tuple[int, int, int],
                  stride: tuple[int, int, int], padding: tuple[int, int, int]) -> Tensor:
    """(M, 4) output sites that some input reaches: o with o * s - p + t = c for a tap t, in range."""
    out_shape = output_shape(shape, kernel=kernel, stride=stride, padding=padding)
    cands = []
    for tap in itertools.product(*(range(k) for k in kernel)):
        num = coords[:, 1:] + torch.tensor(padding, device=coords.device) - torch.tensor(tap, device=coords.device)
        s = torch.tensor(stride, device=coords.device)
        ok = ((num % s) == 0).all(1) & (num >= 0).all(1)
        o = num // s
        ok &= (o < torch.tensor(out_shape, device=coords.device)).all(1)
        cands.append(torch.cat([coords[ok, :1], o[ok]], dim=1))
    sites = torch.cat(cands) if cands else coords.new_zeros(0, 4)
    # unique by linear key (a 1-D unique is far cheaper than unique(dim=0)); sorted, so deterministic
    keys = torch.unique(_keys(sites, out_shape))
    z, y, x = out_shape
    return torch.stack([keys // (z * y * x), (keys // (y * x)) % z, (keys // x) % y, keys % x], dim=1)


class _SparseConvBase(nn.Module):
    def __init__(self, *, in_channels: int, out_channels: int, kernel_size: int | Sequence[int],
                 stride: int | Sequence[int], padding: int | Sequence[int]) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel, self.stride, self.padding = _triple(kernel_size), _triple(stride), _triple(padding)
        taps = math.prod(self.kernel)
        self.weight = nn.Parameter(torch.empty(taps, in_channels, out_channels))
        # nn.Conv3d's default init (Kaiming-uniform, a = sqrt(5)): U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        bound = 1.0 / math.sqrt(in_channels * taps)
        nn.init.uniform_(self.weight, -bound, bound)

    def _apply_taps(self, x: SparseVoxels, out_coords: Tensor, out_shape: tuple[int, int, int]) -> Tensor:
        pairs = self._pairs(x, out_coords)
        out = x.features.new_zeros(len(out_coords), self.out_channels)
        for t, (rows, outs) in pairs.items():
            out = out.index_add(0, outs, x.features[rows] @ self.weight[t])
        return out

    def _pairs(self, x: SparseVoxels, out_coords: Tensor) -> dict[int, tuple[Tensor, Tensor]]:
        """{tap: (input rows, output rows)} of every (input, output) pair the tap connects."""
        dev = x.coords.device
        sorted_keys, order = torch.sort(_keys(x.coords, x.shape))
        taps = torch.tensor(list(itertools.product(*(range(k) for k in self.kernel))), device=dev)  # (T, 3)
        stride, pad = torch.tensor(self.stride, device=dev), torch.tensor(self.padding, device=dev)
        src = (out_coords[None, :, 1:] * stride - pad) + taps[:, None, :]  # (T, M, 3)
        inside = ((src >= 0) & (src < torch.tensor(x.shape, device=dev))).all(-1)  # (T, M)
        batch = out_coords[None, :, :1].expand(len(taps), -1, -1)
        query = _keys(torch.cat([batch, src.clamp_min(0)], dim=-1).reshape(-1, 4), x.shape)
        found, rows = _lookup(sorted_keys, order, query)
        hit = (found & inside.reshape(-1)).nonzero().squeeze(1)  # flat (tap, output) indices, tap-major
        tap_of, out_of = hit // len(out_coords), hit % len(out_coords)
        counts = torch.bincount(tap_of, minlength=len(taps)).tolist()
        return {t: (r, o) for t, (r, o, n) in enumerate(zip(rows[hit].split(counts), out_of.split(counts), counts,
                                                              strict=True)) if n}

    def dense_weight(self) -> Tensor:
        """The (C_out, C_in, kz, ky, kx) weight of the equivalent nn.Conv3d."""
        return self.weight.reshape(*self.kernel, self.in_channels, self.out_channels).permute(4, 3, 0, 1, 2)


class SubMConv3d(_SparseConvBase):
    """Submanifold convolution: stride 1, odd kernel centred on each active site, outputs = inputs."""

    def __init__(self, *, in_channels: int, out_channels: int, kernel_size: int | Sequence[int] = 3) -> None:
        k = _triple(kernel_size)
        if any(a % 2 == 0 for a in k):
            raise ValueError(f"a submanifold convolution needs an odd kernel, got {k}")
        super().__init__(in_channels=in_channels, out_channels=out_channels, kernel_size=k, stride=1,
                         padding=tuple(a // 2 for a in k))

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        return x.replace(self._apply_taps(x, x.coords, x.shape))


class SparseConv3d(_SparseConvBase):
    """Strided sparse convolution: outputs at every strided-grid site that an input reaches."""

    def __init__(self, *, in_channels: int, out_channels: int, kernel_size: int | Sequence[int] = 3,
                 stride: int | Sequence[int] = 2, padding: int | Sequence[int] = 1) -> None:
        super().__init__(in_channels=in_channels, out_channels=out_channels, kernel_size=kernel_size,
                         stride=stride, padding=padding)

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        shape = output_shape(x.shape, kernel=self.kernel, stride=self.stride, padding=self.padding)
        sites = strided_sites(x.coords, x.shape, kernel=self.kernel, stride=self.stride, padding=self.padding)
        return SparseVoxels(features=self._apply_taps(x, sites, shape), coords=sites, shape=shape,
                            batch_size=x.batch_size)


class SparseBNReLU(nn.Module):
    """conv (no bias) -> BatchNorm over the active sites -> ReLU: the one block both baselines stack."""

    def __init__(self, conv: _SparseConvBase, *, eps: float = 1e-3, momentum: float = 0.01) -> None:
        super().__init__()
        self.conv = conv
        self.bn = nn.BatchNorm1d(conv.out_channels, eps=eps, momentum=momentum)

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        y = self.conv(x)
        return y.replace(torch.relu(self.bn(y.features)))
