"""KITTI odometry readers: calib.txt (Tr), poses in the camera frame, one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orchestrator.data import kitti
from orchestrator.errors import DataError

P_LINE = " ".join(["7.0e+02", "0", "6.0e+02", "0", "0", "7.0e+02", "1.8e+02", "0", "0", "0", "1", "0"])
TR = np.array([[0.0, -1.0, 0.0, 0.1], [0.0, 0.0, -1.0, -0.05], [1.0, 0.0, 0.0, -0.3]])  # velo -> cam axes


def _calib(tmp_path: Path, *, tr: bool = True) -> Path:
    lines = [f"P{i}: {P_LINE}" for i in range(4)]
    if tr:
        lines.append("Tr: " + " ".join(str(v) for v in TR.ravel()))
    path = tmp_path / "calib.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_calib_reads_projections_and_tr(tmp_path: Path) -> None:
    calib = kitti.read_calib(path=_calib(tmp_path))
    assert calib["P2"].shape == (3, 4) and calib["Tr"].shape == (4, 4)
    np.testing.assert_array_equal(calib["Tr"][:3], TR)
    # A point 10 m ahead of the Velodyne is 10 m along the camera's optical axis (z), near the image centre.
    x = calib["P2"] @ calib["Tr"] @ np.array([10.0, 0.0, 0.0, 1.0])
    assert x[2] == pytest.approx(9.7) and 0 < x[0] / x[2] < 1241


def test_calib_without_tr_says_where_to_get_it(tmp_path: Path) -> None:
    path = _calib(tmp_path, tr=False)
    with pytest.raises(DataError) as err:
        kitti.read_calib(path=path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: no 'Tr'") and "colour/velodyne archives lacks it" in msg and "\n" not in msg


def test_poses_are_planar_x_z(tmp_path: Path) -> None:
    # Camera frame: y down, z forward. Driving 5 m forward then 2 m right; a 1 m bump in y is height.
    rows = [np.eye(4)[:3].copy() for _ in range(3)]
    rows[1][:, 3] = [0.0, 0.0, 5.0]
    rows[2][:, 3] = [2.0, -1.0, 5.0]
    path = tmp_path / "00.txt"
    path.write_text("".join(" ".join(f"{v:.6e}" for v in r.ravel()) + "\n" for r in rows))
    poses = kitti.read_poses(path=path)
    assert poses.shape == (3, 4, 4)
    np.testing.assert_allclose(kitti.planar_positions(poses=poses), [[0, 0], [0, 5], [2, 5]])


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1\n", ":1: expected 12 numbers (3x4 pose), got 11 fields"),
        ("1 0 0 0 0 1 0 0 0 0 1 x\n", ":1: not a number: 'x'"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n\n1 0 0 0 0 1 0 0 0 0 1 0\n", ":2: blank line inside the poses"),
        ("", "no poses in file"),
    ],
)
def test_malformed_poses(tmp_path: Path, content: str, expected: str) -> None:
    path = tmp_path / "05.txt"
    path.write_text(content)
    with pytest.raises(DataError) as err:
        kitti.read_poses(path=path)
    assert str(err.value).startswith(f"{path}{expected}" if expected.startswith(":") else f"{path}: {expected}")


def test_calib_malformed_line(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    path.write_text(f"P0: {P_LINE}\nTr: 1 2 3\n")
    with pytest.raises(DataError, match=rf"^{path}:2: Tr needs 12 numbers, got 3$"):
        kitti.read_calib(path=path)
