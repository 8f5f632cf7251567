"""40 x 40 m submaps from posed LiDAR scans (DATA_AND_PROTOCOL.md section 1, the code's recipe).

Per scan: RANSAC ground plane removed, ego box dropped, to world, voxel downsampled. All scans
merged, downsampled again, statistical outliers removed; each frame's submap is the map in that
frame's Velodyne coordinates cropped to |x|, |y| < 20 m (z not cropped).

Intensity rides through open3d in the colour channel (voxel downsampling averages colours the
same way it averages positions), so every step keeps (x, y, z, intensity).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from orchestrator.data.kitti360 import transform

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SubmapParams:
    ground_distance: float = 0.2  # [code] RANSAC inlier distance (m)
    ground_max_tilt_deg: float = 15.0  # accept a plane whose normal is within this of vertical
    ground_min_height: float = 0.5  # the sensor must be this far above the plane (else: a roof, a wall)
    ground_tries: int = 3  # planes tried, each rejected one's inliers taken out before the next
    ransac_iterations: int = 300  # ground holds ~40% of a scan: 300 samples all miss it with p ~ 1e-8
    ego_half_size: float = 3.0  # [code] drop |x|, |y| < 3 m around the sensor (the car itself)
    voxel: float = 0.1  # [code] metres, per scan and for the merged map
    outlier_neighbors: int = 40  # [code] statistical outlier removal
    outlier_std: float = 0.3  # [code]
    half_size: float = 20.0  # [code] crop |x|, |y| < 20 m in the frame's Velodyne coordinates
    merge_every: int = 4_000_000  # points accumulated before an intermediate merge (bounds memory)


@dataclass(frozen=True)
class GroundResult:
    kept: np.ndarray  # (M, C) the points that are not ground
    plane: np.ndarray | None  # (4,) a, b, c, d with unit normal pointing up; None when no plane passed
    removed: int


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(points[:, :3].astype(np.float64))
    if points.shape[1] > 3:
        pc.colors = o3d.utility.Vector3dVector(np.repeat(points[:, 3:4].astype(np.float64), 3, axis=1))
    return pc


def _array(pc: o3d.geometry.PointCloud) -> np.ndarray:
    xyz = np.asarray(pc.points)
    inten = np.asarray(pc.colors)[:, :1] if pc.has_colors() else np.zeros((len(xyz), 1))
    return np.hstack([xyz, inten]).astype(np.float32)


def _segment_plane(cloud: o3d.geometry.PointCloud, *, params: SubmapParams) -> tuple[list[float], list[int]]:
    """open3d's RANSAC on one thread: with several (TBB) threads the draws from the seeded
    generator interleave by scheduling, so the plane found (and every byte downstream) would
    change from run to run and with the number of processes preparing in parallel."""
    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        return cloud.segment_plane(distance_threshold=params.ground_distance, ransac_n=3,
                                   num_iterations=params.ransac_iterations)
    finally:
        o3d.utility.set_max_threads(previous)


def remove_ground(*, points: np.ndarray, params: SubmapParams = SubmapParams(), seed: int = 0) -> GroundResult:
    """RANSAC ground plane in sensor coordinates (z up). The plane is accepted only when |n_z| (of
    the unit normal, sign-free: RANSAC returns either orientation) is within `ground_max_tilt_deg`
    of vertical and the sensor lies above it; otherwise its inliers (a facade, a roof) leave the
    candidate set and RANSAC runs again, up to `ground_tries` planes. No plane: nothing removed."""
    candidates = np.arange(len(points))
    min_nz = np.cos(np.deg2rad(params.ground_max_tilt_deg))
    o3d.utility.random.seed(seed)  # segment_plane samples with open3d's global generator
    for attempt in range(params.ground_tries):
        if len(candidates) < 3:
            break
        model, inliers = _segment_plane(_cloud(points[candidates]), params=params)
        model = np.asarray(model, dtype=np.float64)
        model = model / np.linalg.norm(model[:3])
        if model[2] < 0:
            model = -model
        # d = signed height of the sensor origin above the plane (normal now points up).
        if model[2] >= min_nz and model[3] >= params.ground_min_height:
            ground = candidates[np.asarray(inliers, dtype=np.int64)]
            keep = np.ones(len(points), dtype=bool)
            keep[ground] = False
            return GroundResult(kept=points[keep], plane=model, removed=int(len(ground)))
        log.debug("ground attempt %d rejected: normal %s, sensor height %.2f", attempt, model[:3], model[3])
        candidates = np.delete(candidates, np.asarray(inliers, dtype=np.int64))
    log.warning("no ground plane within %.0f deg of horizontal in %d tries; nothing removed",
                params.ground_max_tilt_deg, params.ground_tries)
    return GroundResult(kept=points, plane=None, removed=0)


def drop_ego_box(*, points: np.ndarray, half_size: float) -> np.ndarray:
    inside = (np.abs(points[:, 0]) < half_size) & (np.abs(points[:, 1]) < half_size)
    return points[~inside]


def voxel_downsample(*, points: np.ndarray, voxel: float) -> np.ndarray:
    if len(points) == 0:
        return points.astype(np.float32)
    return _array(_cloud(points).voxel_down_sample(voxel_size=voxel))


def scan_to_world(
    *, points: np.ndarray, velo_to_world: np.ndarray, params: SubmapParams = SubmapParams(), seed: int = 0
) -> np.ndarray:
    """One scan (Velodyne frame, N x 4) -> its non-ground, non-ego points in world, voxelised."""
    kept = remove_ground(points=points, params=params, seed=seed).kept
    kept = drop_ego_box(points=kept, half_size=params.ego_half_size)
    return voxel_downsample(points=transform(points=kept, T=velo_to_world), voxel=params.voxel)


def build_map(*, clouds: Iterable[np.ndarray], params: SubmapParams = SubmapParams()) -> np.ndarray:
    """Merge world clouds, downsample, remove statistical outliers -> (M, 4) float32 world map."""
    pending: list[np.ndarray] = []
    count = 0
    for cloud in clouds:
        pending.append(cloud)
        count += len(cloud)
        if count > params.merge_every:
            # Downsampling is idempotent on a fixed voxel grid up to centroid drift, so merging
            # early only bounds memory; the final downsample below sees every point once more.
            pending = [voxel_downsample(points=np.concatenate(pending), voxel=params.voxel)]
            count = len(pending[0])
    if not pending:
        return np.zeros((0, 4), dtype=np.float32)
    merged = _cloud(np.concatenate(pending)).voxel_down_sample(voxel_size=params.voxel)
    if len(merged.points) > params.outlier_neighbors:
        merged, _ = merged.remove_statistical_outlier(nb_neighbors=params.outlier_neighbors, std_ratio=params.outlier_std)
    return _array(merged)


class SubmapCropper:
    """Crops the world map around frames; a 2-D KD-tree on the map finds the candidate points."""

    def __init__(self, *, world_map: np.ndarray, half_size: float) -> None:
        self._map = world_map
        self._half = half_size
        self._tree = cKDTree(world_map[:, :2]) if len(world_map) else None

    def crop(self, *, velo_to_world: np.ndarray) -> np.ndarray:
        """-> (K, 4) float32 in the frame's Velodyne coordinates, |x|, |y| < half_size."""
        if self._tree is None:
            return np.zeros((0, 4), dtype=np.float32)
        # The square's corners are sqrt(2) * half from the centre, whatever the yaw; +1 m slack
        # because the Velodyne is not exactly level (its x, y axes tilt slightly out of world xy).
        idx = self._tree.query_ball_point(velo_to_world[:2, 3], r=self._half * np.sqrt(2.0) + 1.0)
        local = transform(points=self._map[np.asarray(idx, dtype=np.int64)], T=np.linalg.inv(velo_to_world))
        inside = (np.abs(local[:, 0]) < self._half) & (np.abs(local[:, 1]) < self._half)
        return np.ascontiguousarray(local[inside], dtype=np.float32)


def build_submaps(
    *, scans: Iterable[tuple[int, np.ndarray, np.ndarray]], params: SubmapParams = SubmapParams()
) -> Iterator[tuple[int, np.ndarray]]:
    """(frame, points in Velodyne frame, T_world<-velo) per scan -> (frame, submap) per scan, same order."""
    poses: list[tuple[int, np.ndarray]] = []

    def world_clouds() -> Iterator[np.ndarray]:
        for frame, points, T in scans:
            poses.append((frame, T))
            yield scan_to_world(points=points, velo_to_world=T, params=params, seed=frame)

    world_map = build_map(clouds=world_clouds(), params=params)
    log.info("merged map: %d points from %d scans", len(world_map), len(poses))
    cropper = SubmapCropper(world_map=world_map, half_size=params.half_size)
    for frame, T in poses:
        yield frame, cropper.crop(velo_to_world=T)
