"""Readers for the KITTI odometry layout: sequences/XX/{image_2,velodyne,calib.txt}, poses/XX.txt.

Poses are in the left camera frame (y down), so the planar position is (t_x, t_z).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orchestrator.data.kitti360 import parse_floats, read_text_file
from orchestrator.errors import DataError


def read_calib(*, path: Path) -> dict[str, np.ndarray]:
    """sequences/XX/calib.txt -> {"P0".."P3": 3x4, "Tr": 4x4 T_rectcam0<-velo}.

    The calib.txt inside the colour and velodyne archives has only P0..P3; the one of the
    odometry calibration archive also has Tr, which projecting scans needs.
    """
    out: dict[str, np.ndarray] = {}
    for lineno, raw in enumerate(read_text_file(path=path).splitlines(), start=1):
        if not raw.strip():
            continue
        key, sep, rest = raw.partition(":")
        if not sep:
            raise DataError(f"{path}:{lineno}: expected 'key: 12 numbers', got {raw.strip()[:40]!r}")
        fields = rest.split()
        if len(fields) != 12:
            raise DataError(f"{path}:{lineno}: {key.strip()} needs 12 numbers, got {len(fields)}")
        out[key.strip()] = parse_floats(fields, path=path, line=lineno).reshape(3, 4)
    if "Tr" not in out:
        raise DataError(
            f"{path}: no 'Tr' (velodyne -> camera) entry; the calib.txt inside the colour/velodyne archives "
            "lacks it, use the one from the odometry calibration archive (data_odometry_calib)"
        )
    for key in ("P2",):
        if key not in out:
            raise DataError(f"{path}: no {key!r} entry")
    tr = np.eye(4)
    tr[:3, :] = out["Tr"]
    out["Tr"] = tr
    return out


def read_poses(*, path: Path) -> np.ndarray:
    """poses/XX.txt (12 numbers per line, line i = frame i) -> (N, 4, 4) T_cam0(0)<-cam0(i)."""
    rows: list[np.ndarray] = []
    for lineno, raw in enumerate(read_text_file(path=path).splitlines(), start=1):
        fields = raw.split()
        if not fields:
            # A blank line inside the file would shift every later frame by one: refuse it.
            if any(line.strip() for line in read_text_file(path=path).splitlines()[lineno:]):
                raise DataError(f"{path}:{lineno}: blank line inside the poses (line i is frame i - 1)")
            break
        if len(fields) != 12:
            raise DataError(f"{path}:{lineno}: expected 12 numbers (3x4 pose), got {len(fields)} fields")
        m = np.eye(4)
        m[:3, :] = parse_floats(fields, path=path, line=lineno).reshape(3, 4)
        rows.append(m)
    if not rows:
        raise DataError(f"{path}: no poses in file")
    return np.stack(rows)


def planar_positions(*, poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) camera-frame poses -> (N, 2) planar (east, north) = (t_x, t_z); the camera y axis points down."""
    return np.stack([poses[:, 0, 3], poses[:, 2, 3]], axis=1)


@dataclass(frozen=True)
class KittiLayout:
    root: Path

    def sequences(self) -> list[str]:
        base = self.root / "sequences"
        if not base.is_dir():
            raise DataError(f"{base}: folder not found (is {self.root} a KITTI odometry root?)")
        names = sorted(p.name for p in base.iterdir() if (p / "velodyne").is_dir())
        if not names:
            raise DataError(f"{base}: no <XX>/velodyne folders")
        return names

    def calib(self, seq: str) -> Path:
        return self.root / "sequences" / seq / "calib.txt"

    def poses(self, seq: str) -> Path:
        return self.root / "poses" / f"{seq}.txt"

    def velodyne(self, seq: str, frame: int) -> Path:
        return self.root / "sequences" / seq / "velodyne" / f"{frame:06d}.bin"

    def image(self, seq: str, frame: int) -> Path:
        return self.root / "sequences" / seq / "image_2" / f"{frame:06d}.png"
