"""KITTI-360 readers and chains, on the real sample (facts from its README) and on broken copies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orchestrator.data import kitti360 as k
from orchestrator.data.rig import CAM_TO_POSE, FISHEYES
from orchestrator.errors import DataError

SEQ = "2013_05_28_drive_0000_sync"


def _world_scan(root: Path, frame: int) -> np.ndarray:
    layout = k.Kitti360Layout(root=root)
    poses = k.read_poses(path=layout.poses(SEQ))
    T = k.velo_to_world(
        pose=poses[frame],
        cam_to_pose=k.read_cam_to_pose(path=layout.calibration / "calib_cam_to_pose.txt")["image_00"],
        cam_to_velo=k.read_cam_to_velo(path=layout.calibration / "calib_cam_to_velo.txt"),
    )
    return k.transform(points=k.read_velodyne(path=layout.velodyne(SEQ, frame)), T=T)


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """Unique occupied voxels as one int64 each (21 bits per axis: +-1e6 voxels)."""
    v = np.floor(points[:, :3] / voxel).astype(np.int64) + (1 << 20)
    return np.unique((v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2])


def _voxel_iou(a: np.ndarray, b: np.ndarray, *, voxel: float = 1.0) -> float:
    ka, kb = _voxel_keys(a, voxel), _voxel_keys(b, voxel)
    return len(np.intersect1d(ka, kb, assume_unique=True)) / len(np.union1d(ka, kb))


def test_velodyne_to_world_overlaps_where_frames_see_the_same_street(kitti360_sample: Path) -> None:
    near = _voxel_iou(_world_scan(kitti360_sample, 729), _world_scan(kitti360_sample, 2717))
    far = _voxel_iou(_world_scan(kitti360_sample, 250), _world_scan(kitti360_sample, 1461))
    assert near > 0.3, near
    assert far < 0.05, far


def test_perspective_projection_keeps_a_fifth_of_the_scan(kitti360_sample: Path) -> None:
    layout = k.Kitti360Layout(root=kitti360_sample)
    calib = k.read_perspective(path=layout.calibration / "perspective.txt")
    assert (calib.width, calib.height) == (1408, 376)
    points = k.read_velodyne(path=layout.velodyne(SEQ, 729))
    uv, inside = k.project_perspective(points_velo=points, calib=calib,
                                       cam_to_velo=k.read_cam_to_velo(path=layout.calibration / "calib_cam_to_velo.txt"))
    assert 0.15 <= inside.mean() <= 0.35, inside.mean()
    # Pixel centres at integer coordinates (camera.py): the image spans -0.5 .. size - 0.5.
    assert np.all((uv[inside] >= -0.5) & (uv[inside] <= [1407.5, 375.5]))


def test_poses_have_gaps_and_agree_with_cam0_to_world(kitti360_sample: Path) -> None:
    layout = k.Kitti360Layout(root=kitti360_sample)
    poses = k.read_poses(path=layout.poses(SEQ))
    c2w = k.read_cam0_to_world(path=layout.poses(SEQ).parent / "cam0_to_world.txt")  # trailing spaces
    assert len(poses) == len(c2w) == 10514
    assert 0 not in poses and 1 in poses and 2 not in poses  # gaps are normal
    calib = k.read_perspective(path=layout.calibration / "perspective.txt")
    c2p = k.read_cam_to_pose(path=layout.calibration / "calib_cam_to_pose.txt")
    # T_world<-rectcam0 = T_world<-imu . T_imu<-cam0 . inv(R_rect): the two files describe one trajectory.
    for f in (250, 729, 2939):
        np.testing.assert_allclose(c2w[f], poses[f] @ c2p["image_00"] @ np.linalg.inv(calib.R_rect), atol=2e-3)


def test_calibration_readers_match_the_rig_constants(kitti360_sample: Path) -> None:
    calib = kitti360_sample / "calibration"
    c2p = k.read_cam_to_pose(path=calib / "calib_cam_to_pose.txt")
    assert set(c2p) == {"image_00", "image_01", "image_02", "image_03"}
    for name, T in c2p.items():
        np.testing.assert_allclose(T, CAM_TO_POSE[name], atol=1e-9)
    for name in ("image_02", "image_03"):
        assert k.read_fisheye_yaml(path=calib / f"{name}.yaml") == FISHEYES[name]


def test_velodyne_reader_drops_nan_rows(tmp_path: Path) -> None:
    pts = np.arange(12, dtype=np.float32).reshape(3, 4)
    pts[1, 2] = np.nan
    pts.tofile(tmp_path / "a.bin")
    out = k.read_velodyne(path=tmp_path / "a.bin")
    assert out.dtype == np.float32 and out.shape == (2, 4)


def _write(path: Path, content: str | bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


POSE_LINE = "5 " + " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]) + "\n"


@pytest.mark.parametrize(
    ("reader", "content", "expected"),
    [
        (k.read_velodyne, b"\x00" * 18, "not a multiple of 16"),
        (k.read_velodyne, b"", "empty point cloud"),
        (k.read_velodyne, np.full((4, 4), np.nan, dtype=np.float32).tobytes(), "no finite points"),
        (k.read_poses, POSE_LINE + "7 1 0 0\n", ":2: expected a frame number and 12 numbers, got 4 fields"),
        (k.read_poses, POSE_LINE + "x" + POSE_LINE[1:], ":2: frame number is not an integer"),
        (k.read_poses, POSE_LINE.replace(" 0 ", " zero ", 1), ":1: not a number: 'zero'"),
        (k.read_poses, POSE_LINE + POSE_LINE, ":2: frame 5 appears twice"),
        (k.read_poses, "\n\n", "no poses in file"),
        (k.read_cam_to_velo, "1 2 3\n", ":1: expected 12 numbers, got 3"),
        (k.read_cam_to_pose, "image_00: 1 2 3\n", ":1: image_00 needs 12 numbers, got 3"),
        (k.read_perspective, "S_rect_00: 1408 376\n", "missing entry 'P_rect_00'"),
        (k.read_fisheye_yaml, "%YAML:1.0\nmodel_type: KANNALA\n", "model_type must be MEI"),
        (k.read_fisheye_yaml, "%YAML:1.0\nmodel_type: MEI\nmirror_parameters:\n   xi: abc\n", "mirror_parameters.xi"),
    ],
)
def test_malformed_input_names_file_and_problem(tmp_path: Path, reader, content, expected: str) -> None:
    path = _write(tmp_path / "input.file", content)
    with pytest.raises(DataError) as err:
        reader(path=path)
    message = str(err.value)
    assert "\n" not in message
    assert str(path) in message
    assert expected in message


@pytest.mark.parametrize(
    "reader", [k.read_velodyne, k.read_poses, k.read_cam_to_velo, k.read_fisheye_yaml, k.read_image]
)
def test_missing_file_is_a_data_error(tmp_path: Path, reader) -> None:
    with pytest.raises(DataError, match=r"absent\.x: file not found"):
        reader(path=tmp_path / "absent.x")


def test_image_of_the_wrong_size(tmp_path: Path) -> None:
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((10, 20, 3), np.uint8))
    assert k.read_image(path=tmp_path / "a.png", size=(10, 20)).shape == (10, 20, 3)
    with pytest.raises(DataError, match=r"a\.png: image is 10x20 \(HxW\), expected 376x1408"):
        k.read_image(path=tmp_path / "a.png", size=(376, 1408))
    _write(tmp_path / "b.png", b"not a png")
    with pytest.raises(DataError, match=r"b\.png: cannot decode image"):
        k.read_image(path=tmp_path / "b.png")
