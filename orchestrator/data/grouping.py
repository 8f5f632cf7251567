"""Point grouping (FPS centres + exact kNN) in numpy/open3d, run inside DataLoader workers.

The one grouping of the project (the model takes grouped input), for one cloud:
points (N, 3) -> neighbourhoods (G, k, 3) centred on their centre, centres (G, 3); FPS starts at
index 0; kNN is exact and every group holds its own centre (as its first member).

FPS is open3d's C++ `PointCloud.farthest_point_down_sample` (legacy API: about 100x faster
than the tensor API's on CPU in open3d 0.20). It returns the selected points in ascending
index order, not in selection order, so the centres come out sorted by point index. The
point tower is permutation-invariant over tokens (position embeddings come from the centres,
NetVLAD sums over tokens), so only the set of centres matters; the tests compare sets.
The original indices travel through open3d in the `normals` channel (float64 holds every
int below 2**53 exactly), which survives the selection unchanged.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree


def farthest_point_indices(points: NDArray[np.floating], *, num_samples: int) -> NDArray[np.int64]:
    """Indices (num_samples,) of open3d's farthest point sampling from index 0, ascending."""
    n = len(points)
    if not 1 <= num_samples <= n:
        raise ValueError(f"num_samples must be in [1, {n}] for a cloud of {n} points, got {num_samples=}")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    carrier = np.zeros((n, 3), dtype=np.float64)
    carrier[:, 0] = np.arange(n)
    cloud.normals = o3d.utility.Vector3dVector(carrier)
    picked = cloud.farthest_point_down_sample(num_samples, 0)
    return np.asarray(picked.normals)[:, 0].astype(np.int64)


def group_indices(points: NDArray[np.floating], *, num_groups: int, group_size: int) -> NDArray[np.int64]:
    """(G, k) indices into `points`: row g = the k nearest points of centre g, centre first."""
    n = len(points)
    if not 1 <= group_size <= n:
        raise ValueError(f"group_size must be in [1, {n}] for a cloud of {n} points, got {group_size=}")
    centres = farthest_point_indices(points, num_samples=num_groups)
    xyz = np.asarray(points, dtype=np.float64)
    _, knn = cKDTree(xyz).query(xyz[centres], k=group_size)
    knn = np.asarray(knn, dtype=np.int64).reshape(num_groups, group_size)
    # With duplicated points (sampling with replacement) a twin at distance 0 may precede the
    # centre or push it out of the k: put the centre's own index first in every row.
    has_centre = knn == centres[:, None]
    missing = ~has_centre.any(axis=1)
    knn[missing, -1] = centres[missing]
    has_centre[missing, -1] = True
    order = np.argsort(~has_centre, axis=1, kind="stable")  # centre's column first, others keep distance order
    return np.take_along_axis(knn, order, axis=1)


def gather_groups(
    points: NDArray[np.floating], indices: NDArray[np.integer]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Indices (G, k) with the centre first -> (neighbourhoods (G, k, 3) centred, centres (G, 3)), float32."""
    xyz = np.asarray(points, dtype=np.float32)
    centres = xyz[indices[:, 0]]  # (G, 3)
    neighbourhoods = xyz[indices] - centres[:, None, :]  # (G, k, 3)
    return neighbourhoods, centres


def group_points(
    points: NDArray[np.floating], *, num_groups: int, group_size: int
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """points (N, 3) -> (neighbourhoods (G, k, 3) centred on their centre, centres (G, 3))."""
    return gather_groups(points, group_indices(points, num_groups=num_groups, group_size=group_size))


def group_batch(
    points: NDArray[np.floating], *, num_groups: int, group_size: int
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """`group_points` per cloud of a batch: (B, N, 3) -> ((B, G, k, 3), (B, G, 3)), for tests and benchmarks."""
    pairs = [group_points(p, num_groups=num_groups, group_size=group_size) for p in np.asarray(points)]
    return np.stack([n for n, _ in pairs]), np.stack([c for _, c in pairs])
