"""Submaps: RANSAC ground removal with the normal check, cropping, and the whole recipe on real scans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orchestrator.data import kitti360 as k
from orchestrator.data.splits import assign_roles
from orchestrator.data.submaps import SubmapCropper, SubmapParams, build_submaps, remove_ground

SEQ = "2013_05_28_drive_0000_sync"


def test_ground_removal_on_a_real_scan(kitti360_sample: Path) -> None:
    layout = k.Kitti360Layout(root=kitti360_sample)
    points = k.read_velodyne(path=layout.velodyne(SEQ, 729))
    result = remove_ground(points=points)
    assert result.plane is not None
    tilt = np.degrees(np.arccos(abs(result.plane[2])))
    assert tilt < 10.0, tilt
    assert 0.2 <= result.removed / len(points) <= 0.8, result.removed / len(points)
    assert len(result.kept) == len(points) - result.removed
    # What is left is not the road: few kept points lie within 0.2 m of the found plane.
    dist = np.abs(result.kept[:, :3].astype(np.float64) @ result.plane[:3] + result.plane[3])
    assert np.mean(dist < 0.2) < 0.05


def _street(rng: np.random.Generator, *, wall_points: int) -> np.ndarray:
    """Ground 1.7 m below the sensor, and a big facade (more points than the ground) along y = 6."""
    ground = np.c_[rng.uniform(-30, 30, (3000, 2)), np.full(3000, -1.7) + rng.normal(0, 0.02, 3000)]
    wall = np.c_[rng.uniform(-30, 30, wall_points), np.full(wall_points, 6.0), rng.uniform(-1.7, 15, wall_points)]
    pts = np.r_[ground, wall]
    return np.c_[pts, rng.uniform(0, 1, len(pts))].astype(np.float32)


def test_a_dominant_facade_is_rejected_and_the_ground_found_on_retry() -> None:
    pts = _street(np.random.default_rng(0), wall_points=8000)
    result = remove_ground(points=pts)
    assert result.plane is not None
    assert abs(result.plane[2]) > 0.99  # the ground, not the wall (whose normal is horizontal)
    assert abs(result.plane[3] - 1.7) < 0.05  # sensor 1.7 m above it
    assert 2900 <= result.removed <= 3000


def test_no_horizontal_plane_removes_nothing() -> None:
    rng = np.random.default_rng(1)
    # Only two vertical walls: a plane check on the signed n_z, or none, would drop a wall.
    a = np.c_[rng.uniform(-20, 20, 4000), np.full(4000, 5.0), rng.uniform(-2, 10, 4000)]
    b = np.c_[np.full(4000, 8.0), rng.uniform(-20, 20, 4000), rng.uniform(-2, 10, 4000)]
    pts = np.c_[np.r_[a, b], np.zeros(8000)].astype(np.float32)
    result = remove_ground(points=pts, params=SubmapParams(ground_tries=2))
    assert result.plane is None and result.removed == 0 and len(result.kept) == len(pts)


def test_cropper_returns_points_in_the_frame_coordinates() -> None:
    rng = np.random.default_rng(2)
    world = np.c_[rng.uniform(-100, 100, (20000, 2)), rng.uniform(0, 5, 20000), rng.uniform(0, 1, 20000)]
    yaw = np.deg2rad(30.0)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = [10.0, -5.0, 1.0]
    crop = SubmapCropper(world_map=world.astype(np.float32), half_size=20.0).crop(velo_to_world=T)
    assert crop.dtype == np.float32 and crop.shape[1] == 4
    assert np.all(np.abs(crop[:, :2]) < 20.0)
    # Same count as brute force over the whole map (the KD-tree prefilter loses nothing).
    local = k.transform(points=world, T=np.linalg.inv(T))
    assert len(crop) == int(np.sum((np.abs(local[:, 0]) < 20) & (np.abs(local[:, 1]) < 20)))


@pytest.mark.slow  # ~6 s: the merged-map pipeline on two real scans (prepare tests cover it too)
def test_real_submaps_are_40m_squares_around_each_frame(kitti360_sample: Path) -> None:
    layout = k.Kitti360Layout(root=kitti360_sample)
    poses = k.read_poses(path=layout.poses(SEQ))
    c2p = k.read_cam_to_pose(path=layout.calibration / "calib_cam_to_pose.txt")["image_00"]
    c2v = k.read_cam_to_velo(path=layout.calibration / "calib_cam_to_velo.txt")
    frames = (729, 2717)
    scans = [(f, k.read_velodyne(path=layout.velodyne(SEQ, f)),
              k.velo_to_world(pose=poses[f], cam_to_pose=c2p, cam_to_velo=c2v)) for f in frames]
    submaps = dict(build_submaps(scans=iter(scans)))
    assert list(submaps) == list(frames)
    for sub in submaps.values():
        assert sub.dtype == np.float32 and sub.shape[1] == 4 and len(sub) > 10000
        assert np.all(np.abs(sub[:, :2]) < 20.0)
        assert np.all(np.abs(sub[:, :2]).max(axis=0) > 19.0)  # fills the square
        assert 0.0 <= sub[:, 3].min() and sub[:, 3].max() <= 1.0  # reflectance survives the pipeline
    # 729 and 2717 are 6.8 m apart: the merged map gives them mostly the same points.
    world = [k.transform(points=submaps[f], T=T) for f, _, T in scans]
    keys = [np.unique(np.floor(w[:, :3] / 0.5).astype(np.int64), axis=0) for w in world]
    both = np.concatenate(keys)
    union = len(np.unique(both, axis=0))
    assert (len(both) - union) / union > 0.4  # voxel IoU: |A & B| = |A| + |B| - |A | B|
    # From its own scan alone, a frame's submap has nothing in the ego box (the car, the driver).
    (_, alone), = build_submaps(scans=iter(scans[:1]))
    assert not np.any((np.abs(alone[:, 0]) < 2.9) & (np.abs(alone[:, 1]) < 2.9))


def test_split_every_three_metres_of_travel() -> None:
    positions = np.c_[np.arange(0, 10.5, 0.5), np.zeros(21)]  # 0.5 m steps
    roles = assign_roles(positions=positions)
    queries = [i for i, r in enumerate(roles) if r == "query"]
    assert queries == [7, 14]  # 3.5 m > 3 m travelled since the start / the last query
    assert roles.count("database") == 19
    # A vehicle standing still never makes a query.
    assert set(assign_roles(positions=np.zeros((50, 2)))) == {"database"}
