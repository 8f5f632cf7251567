"""Hard voxelisation of LiDAR clouds and the projection of voxels into a camera image, as pure functions.

`voxelize` follows the rules of the KITTI baselines' code (METHOD.md section 9): points outside
the range are dropped, the grid has round(extent / size) cells per axis, points fill their voxel
first come first served up to `max_points`, and voxels are kept in the order their first point
arrives, up to `max_voxels`. Instead of a padded (V, P, 3) array it returns the kept points flat
with the index of their voxel, which is all the voxel encoder needs.

Coordinates are (z, y, x) cell indices (the sparse convolution's order), x forward, y left, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Voxels:
    points: Tensor  # (M, 3) kept points, xyz
    voxel_of: Tensor  # (M,) int64: index into coords of each kept point's voxel
    coords: Tensor  # (V, 3) int64: (z, y, x) cell of each voxel, voxels in order of first arrival
    centres: Tensor  # (V, 3) xyz of each voxel's centre


def grid_shape(*, voxel_size: tuple[float, float, float], point_range: tuple[float, ...]) -> tuple[int, int, int]:
    """(Z, Y, X) cells: round(extent / size) per axis."""
    size = voxel_size
    nx, ny, nz = (round((point_range[i + 3] - point_range[i]) / size[i]) for i in range(3))
    return nz, ny, nx


def voxelize(points: Tensor, *, voxel_size: tuple[float, float, float], point_range: tuple[float, ...],
             max_points: int, max_voxels: int) -> Voxels:
    """(N, 3) points -> the kept points, their voxel, and the voxels' cells and centres."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {tuple(points.shape)}")
    dev = points.device
    size = torch.tensor(voxel_size, dtype=points.dtype, device=dev)
    lo = torch.tensor(point_range[:3], dtype=points.dtype, device=dev)
    nz, ny, nx = grid_shape(voxel_size=voxel_size, point_range=point_range)
    dims = torch.tensor((nx, ny, nz), device=dev)
    cell = torch.floor((points - lo) / size).long()  # (N, 3) as (x, y, z)
    keep = ((cell >= 0) & (cell < dims)).all(1) & torch.isfinite(points).all(1)
    idx = keep.nonzero().squeeze(1)  # arrival order of the in-range points
    cell = cell[idx]
    key = (cell[:, 2] * ny + cell[:, 1]) * nx + cell[:, 0]
    uniq, inverse = torch.unique(key, return_inverse=True)
    # order the voxels by the arrival of their first point
    arrival = torch.arange(len(idx), device=dev)
    first = torch.full((len(uniq),), len(idx), device=dev, dtype=torch.long).scatter_reduce(
        0, inverse, arrival, reduce="amin")
    by_arrival = torch.argsort(first)
    rank_of_voxel = torch.empty_like(by_arrival)
    rank_of_voxel[by_arrival] = torch.arange(len(uniq), device=dev)
    voxel = rank_of_voxel[inverse]  # (M,) voxel id in arrival order
    # rank of each point inside its voxel (stable sort keeps the arrival order within a voxel)
    order = torch.sort(voxel, stable=True).indices
    sorted_voxel = voxel[order]
    starts = torch.searchsorted(sorted_voxel, sorted_voxel, right=False)
    rank = torch.empty_like(voxel)
    rank[order] = torch.arange(len(voxel), device=dev) - starts
    ok = (rank < max_points) & (voxel < max_voxels)
    kept_voxels = min(len(uniq), max_voxels)
    ucell = torch.stack([uniq // (nx * ny), (uniq // nx) % ny, uniq % nx], dim=1)
    coords = ucell[by_arrival[:kept_voxels]]  # (V, 3) z, y, x
    centres = lo + (coords.flip(1).to(points.dtype) + 0.5) * size
    return Voxels(points=points[idx[ok]], voxel_of=voxel[ok], coords=coords, centres=centres)


def project_to_image(xyz: Tensor, *, intrinsics: tuple[float, float, float, float],
                     grid: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """LiDAR-frame points (N, 3) -> (row, column) cells of an h x w feature grid, depth, and in-image mask.

    The camera looks along the LiDAR's x axis: x_cam = -y, y_cam = -z, z_cam = x (VXP's axis map,
    no further extrinsic). `intrinsics` = (fx, fy, cx, cy) divided by the image width / height,
    so they scale to any grid: u = (fx * x_cam / z_cam + cx) * w, v likewise with h. A point is in
    the image when it is in front (z_cam > 0) and its cell floor(u), floor(v) is inside the grid.
    """
    fx, fy, cx, cy = intrinsics
    h, w = grid
    xc, yc, zc = -xyz[:, 1], -xyz[:, 2], xyz[:, 0]
    front = zc > 1e-6
    safe = torch.where(front, zc, torch.ones_like(zc))
    u = (fx * xc / safe + cx) * w
    v = (fy * yc / safe + cy) * h
    col, row = torch.floor(u).long(), torch.floor(v).long()
    inside = front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    return torch.stack([row.clamp(0, h - 1), col.clamp(0, w - 1)], dim=1), zc, inside
