"""Camera models: MEI, equirectangular and pinhole projections (pure numpy)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from orchestrator.data import camera, kitti360, rig
from orchestrator.data.camera import MeiCamera

FISHEYES = sorted(rig.FISHEYES)


def _hand_mei(p: tuple[float, float, float], c: MeiCamera) -> tuple[float, float]:
    """The MEI model written out scalar by scalar, independently of the vectorised code."""
    n = math.sqrt(p[0] ** 2 + p[1] ** 2 + p[2] ** 2)
    sx, sy, sz = p[0] / n, p[1] / n, p[2] / n
    x, y = sx / (sz + c.xi), sy / (sz + c.xi)
    r2 = x * x + y * y
    rad = 1 + c.k1 * r2 + c.k2 * r2 * r2
    xd = x * rad + 2 * c.p1 * x * y + c.p2 * (r2 + 2 * x * x)
    yd = y * rad + 2 * c.p2 * x * y + c.p1 * (r2 + 2 * y * y)
    return c.gamma1 * xd + c.u0, c.gamma2 * yd + c.v0


@pytest.mark.parametrize("name", FISHEYES)
def test_mei_unproject_then_project_round_trips(name: str) -> None:
    cam = rig.FISHEYES[name]
    pix = np.random.default_rng(0).uniform(-0.5, cam.width - 0.5, size=(20000, 2))
    rays, valid = camera.mei_unproject(pixels=pix, cam=cam)
    assert valid.mean() > 0.8  # the lens circle covers most of the square image
    np.testing.assert_allclose(np.linalg.norm(rays[valid], axis=1), 1.0, atol=1e-12)
    uv, valid2 = camera.mei_project(points=rays[valid] * 7.5, cam=cam)  # depth does not matter
    assert valid2.all()
    assert np.abs(uv - pix[valid]).max() < 1e-3


@pytest.mark.parametrize("name", FISHEYES)
def test_mei_project_then_unproject_round_trips_rays(name: str) -> None:
    cam = rig.FISHEYES[name]
    rng = np.random.default_rng(1)
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    uv, valid = camera.mei_project(points=d, cam=cam)
    assert 0.3 < valid.mean() < 0.7  # about a hemisphere (~185 deg) is inside the image
    back, ok = camera.mei_unproject(pixels=uv[valid], cam=cam)
    assert ok.all()
    assert np.linalg.norm(back - d[valid], axis=1).max() < 1e-9  # chord ~ angle in radians


def test_mei_projection_of_the_sample_calibration_matches_a_hand_computed_point(kitti360_sample) -> None:
    cam = kitti360.read_fisheye_yaml(path=kitti360_sample / "calibration" / "image_02.yaml")
    assert cam == rig.FISHEYES["image_02"]  # the embedded constants are the sample's numbers
    p = (1.0, 0.5, 2.0)
    # By hand: |p| = sqrt(5.25); s = p/|p|; (x, y) = (s_x, s_y)/(s_z + xi) = (0.1414.., 0.0707..);
    # r^2 = 0.024997; radial 1 + k1 r^2 + k2 r^4 = 1.001454; u = 1336.32 * 0.141633 + 716.94 = 906.24
    # (0.141633 = x * radial + the tangential terms, ~2e-5); v likewise 800.38.
    u, v = _hand_mei(p, cam)
    assert u == pytest.approx(906.238, abs=0.01) and v == pytest.approx(800.381, abs=0.01)
    uv, valid = camera.mei_project(points=np.array([p]), cam=cam)
    assert valid[0]
    np.testing.assert_allclose(uv[0], (u, v), atol=1e-9)
    # KITTI-360's own script drops p1/p2: the difference is sub-pixel here.
    uv_radial, _ = camera.mei_project(points=np.array([p]), cam=cam, tangential=False)
    assert 0 < np.abs(uv_radial[0] - uv[0]).max() < 1.0


@pytest.mark.parametrize("name", FISHEYES)
def test_mei_optical_axis_hits_the_principal_point_and_far_side_is_invalid(name: str) -> None:
    cam = rig.FISHEYES[name]
    uv, valid = camera.mei_project(points=np.array([[0.0, 0.0, 3.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]), cam=cam)
    np.testing.assert_allclose(uv[0], (cam.u0, cam.v0), atol=1e-12)
    assert valid.tolist() == [True, False, False]


@pytest.mark.parametrize("factor", [0.1, 0.25, 0.5])
def test_scaled_camera_maps_pixel_edges_consistently(factor: float) -> None:
    cam = rig.FISHEYES["image_03"]
    small = cam.scaled(factor=factor)
    assert small.width == round(cam.width * factor)
    d = np.random.default_rng(2).normal(size=(500, 3)) + np.array([0, 0, 2.0])
    uv, valid = camera.mei_project(points=d, cam=cam)
    uv_s, _ = camera.mei_project(points=d, cam=small)
    np.testing.assert_allclose(uv_s[valid], factor * (uv[valid] + 0.5) - 0.5, atol=1e-9)


def test_scaled_rejects_non_positive_factor() -> None:
    with pytest.raises(ValueError, match="factor"):
        rig.FISHEYES["image_02"].scaled(factor=0.0)


@pytest.mark.parametrize(("height", "width"), [(64, 128), (512, 1024), (7, 13)])
def test_equirect_pixel_ray_round_trip(height: int, width: int) -> None:
    rng = np.random.default_rng(3)
    pix = np.column_stack([rng.uniform(-0.5, width - 0.5, 3000), rng.uniform(-0.5, height - 0.5, 3000)])
    rays = camera.equirect_pixel_to_ray(pixels=pix, height=height, width=width)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    back = camera.equirect_ray_to_pixel(rays=rays * 3.0, height=height, width=width)
    err = np.abs(back - pix)
    err[:, 0] = np.minimum(err[:, 0], width - err[:, 0])  # the seam behind the vehicle wraps
    assert err.max() < 1e-9


def test_equirect_conventions_forward_left_up() -> None:
    h, w = 64, 128
    rays = camera.equirect_rays(height=h, width=w)
    assert rays.shape == (h, w, 3)
    # Centre of the image (between the middle pixels) looks forward, a quarter to the left looks +y (left).
    fwd = camera.equirect_ray_to_pixel(rays=np.array([[1.0, 0, 0]]), height=h, width=w)[0]
    left = camera.equirect_ray_to_pixel(rays=np.array([[0, 1.0, 0]]), height=h, width=w)[0]
    right = camera.equirect_ray_to_pixel(rays=np.array([[0, -1.0, 0]]), height=h, width=w)[0]
    np.testing.assert_allclose(fwd, (w / 2 - 0.5, h / 2 - 0.5), atol=1e-9)
    np.testing.assert_allclose(left, (w / 4 - 0.5, h / 2 - 0.5), atol=1e-9)
    np.testing.assert_allclose(right, (3 * w / 4 - 0.5, h / 2 - 0.5), atol=1e-9)
    assert rays[0, :, 2].min() > 0.99 and rays[-1, :, 2].max() < -0.99  # top row up, bottom row down


def test_perspective_projection_of_the_principal_ray_and_behind_camera() -> None:
    pts = np.array([[0.0, 0.0, 10.0], [1.0, -0.5, 5.0], [0.0, 0.0, -2.0]])
    uv, depth, valid = camera.perspective_project(points=pts, projection=rig.P_RECT_00,
                                                  width=rig.S_RECT_00[0], height=rig.S_RECT_00[1])
    np.testing.assert_allclose(uv[0], (rig.P_RECT_00[0, 2], rig.P_RECT_00[1, 2]))
    f = rig.P_RECT_00[0, 0]
    np.testing.assert_allclose(uv[1], (rig.P_RECT_00[0, 2] + f * 0.2, rig.P_RECT_00[1, 2] - f * 0.1))
    assert depth.tolist() == [10.0, 5.0, -2.0]
    assert valid.tolist() == [True, True, False]
    with pytest.raises(ValueError, match="3x4"):
        camera.perspective_project(points=pts, projection=np.eye(4))


def test_rig_frames_match_the_kitti360_conventions() -> None:
    # Fisheye optical axes in the vehicle frame (x fwd, y left, z up): image_02 left, image_03 right.
    to_vehicle = rig.IMU_TO_VEHICLE[:3, :3]
    axis02 = to_vehicle @ rig.CAM_TO_POSE["image_02"][:3, 2]
    axis03 = to_vehicle @ rig.CAM_TO_POSE["image_03"][:3, 2]
    assert axis02[1] > 0.99 and axis03[1] < -0.99
    # The Velodyne sits upright (z up) about 0.84 m above the IMU.
    velo_in_vehicle = rig.IMU_TO_VEHICLE @ rig.VELO_TO_POSE
    assert velo_in_vehicle[2, 2] > 0.99 and velo_in_vehicle[2, 3] == pytest.approx(0.836, abs=0.01)
    for t in (*rig.CAM_TO_POSE.values(), rig.CAM0_TO_VELO, rig.PANO_TO_POSE):
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=2e-6)


def test_calibration_writers_round_trip_through_the_kitti360_readers(tmp_path, kitti360_sample) -> None:
    written = rig.write_calibration(folder=tmp_path)
    assert {p.name for p in written} == {p.name for p in (kitti360_sample / "calibration").iterdir()}
    assert (tmp_path / "image_02.yaml").read_text().startswith("%YAML:1.0\n")
    for name in ("image_02", "image_03"):
        ours = kitti360.read_fisheye_yaml(path=tmp_path / f"{name}.yaml")
        real = kitti360.read_fisheye_yaml(path=kitti360_sample / "calibration" / f"{name}.yaml")
        assert ours == real
    ours_pose = kitti360.read_cam_to_pose(path=tmp_path / "calib_cam_to_pose.txt")
    real_pose = kitti360.read_cam_to_pose(path=kitti360_sample / "calibration" / "calib_cam_to_pose.txt")
    assert ours_pose.keys() == real_pose.keys()
    for k in real_pose:
        np.testing.assert_allclose(ours_pose[k], real_pose[k], atol=1e-10)
    np.testing.assert_allclose(kitti360.read_cam_to_velo(path=tmp_path / "calib_cam_to_velo.txt"),
                               kitti360.read_cam_to_velo(path=kitti360_sample / "calibration" / "calib_cam_to_velo.txt"),
                               atol=1e-10)
    persp = kitti360.read_perspective(path=tmp_path / "perspective.txt")
    np.testing.assert_allclose(persp.P_rect, rig.P_RECT_00)
    np.testing.assert_allclose(persp.R_rect[:3, :3], rig.R_RECT_00)
    assert (persp.width, persp.height) == rig.S_RECT_00


def test_cam0_to_world_chain_reproduces_the_real_file(kitti360_sample) -> None:
    # synth writes cam0_to_world.txt as poses . T_imu<-cam0 . inv(R_rect_00); the real file agrees.
    folder = kitti360_sample / "data_poses" / "2013_05_28_drive_0000_sync"
    poses = kitti360.read_poses(path=folder / "poses.txt")
    cam0 = kitti360.read_cam0_to_world(path=folder / "cam0_to_world.txt")
    rect = np.eye(4)
    rect[:3, :3] = rig.R_RECT_00
    frames = sorted(set(poses) & set(cam0))[:50]
    assert len(frames) == 50
    for f in frames:
        np.testing.assert_allclose(poses[f] @ rig.CAM_TO_POSE["image_00"] @ np.linalg.inv(rect), cam0[f], atol=2e-3)
