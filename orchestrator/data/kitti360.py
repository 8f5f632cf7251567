"""Readers for the KITTI-360 on-disk formats and the calibration chains between its sensors.

Every reader raises DataError with one line naming the file (and line) at fault. Geometry is
pure functions on 4x4 matrices (p' = T p, homogeneous column vectors).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from orchestrator.data.camera import MeiCamera, perspective_project
from orchestrator.errors import DataError

PANORAMA_DIR = "data_2d_pano"  # synthetic roots only: <PANORAMA_DIR>/<seq>/<frame:010d>.png


# --------------------------------------------------------------------------- low-level parsing


def read_text_file(*, path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: cannot read ({err.__class__.__name__}: {err})") from None


def parse_floats(fields: list[str], *, path: Path, line: int) -> np.ndarray:
    try:
        values = np.array([float(x) for x in fields], dtype=np.float64)
    except ValueError:
        bad = next(x for x in fields if not _is_float(x))
        raise DataError(f"{path}:{line}: not a number: {bad!r}") from None
    if not np.all(np.isfinite(values)):
        raise DataError(f"{path}:{line}: non-finite value")
    return values


def _is_float(x: str) -> bool:
    try:
        float(x)
    except ValueError:
        return False
    return True


def _homogeneous(m34: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :] = m34.reshape(3, 4)
    return out


def _frame_matrix_file(path: Path, *, numbers: int) -> dict[int, np.ndarray]:
    """`frame n1 ... nK` per line -> {frame: values}; blank lines are allowed, anything else is an error."""
    out: dict[int, np.ndarray] = {}
    for lineno, raw in enumerate(read_text_file(path=path).splitlines(), start=1):
        fields = raw.split()  # also drops the trailing space cam0_to_world.txt lines end with
        if not fields:
            continue
        if len(fields) != numbers + 1:
            raise DataError(
                f"{path}:{lineno}: expected a frame number and {numbers} numbers, got {len(fields)} fields"
            )
        try:
            frame = int(fields[0])
        except ValueError:
            raise DataError(f"{path}:{lineno}: frame number is not an integer: {fields[0]!r}") from None
        if frame in out:
            raise DataError(f"{path}:{lineno}: frame {frame} appears twice")
        out[frame] = parse_floats(fields[1:], path=path, line=lineno)
    if not out:
        raise DataError(f"{path}: no poses in file")
    return out


def _keyed_file(path: Path) -> dict[str, tuple[int, list[str]]]:
    """`key: v1 v2 ...` per line -> {key: (line number, fields)}."""
    out: dict[str, tuple[int, list[str]]] = {}
    for lineno, raw in enumerate(read_text_file(path=path).splitlines(), start=1):
        if not raw.strip():
            continue
        key, sep, rest = raw.partition(":")
        if not sep:
            raise DataError(f"{path}:{lineno}: expected 'key: values', got {raw.strip()[:40]!r}")
        out[key.strip()] = (lineno, rest.split())
    return out


def _matrix_entry(path: Path, entries: dict[str, tuple[int, list[str]]], key: str, shape: tuple[int, int]) -> np.ndarray:
    if key not in entries:
        raise DataError(f"{path}: missing entry {key!r}")
    lineno, fields = entries[key]
    n = shape[0] * shape[1]
    if len(fields) != n:
        raise DataError(f"{path}:{lineno}: {key} needs {n} numbers, got {len(fields)}")
    return parse_floats(fields, path=path, line=lineno).reshape(shape)


# --------------------------------------------------------------------------- poses and calibration


def read_poses(*, path: Path) -> dict[int, np.ndarray]:
    """data_poses/<seq>/poses.txt -> {frame: 4x4 T_world<-imu}. Frames are sparse (gaps are normal)."""
    return {f: _homogeneous(v) for f, v in _frame_matrix_file(path, numbers=12).items()}


def read_cam0_to_world(*, path: Path) -> dict[int, np.ndarray]:
    """data_poses/<seq>/cam0_to_world.txt -> {frame: 4x4 T_world<-rectified cam0}."""
    return {f: v.reshape(4, 4) for f, v in _frame_matrix_file(path, numbers=16).items()}


def read_cam_to_pose(*, path: Path) -> dict[str, np.ndarray]:
    """calibration/calib_cam_to_pose.txt -> {"image_00": 4x4 T_imu<-cam00, ...}."""
    entries = _keyed_file(path)
    if not entries:
        raise DataError(f"{path}: no camera entries")
    return {key: _homogeneous(_matrix_entry(path, entries, key, (3, 4))) for key in entries}


def read_cam_to_velo(*, path: Path) -> np.ndarray:
    """calibration/calib_cam_to_velo.txt (one line of 12 numbers) -> 4x4 T_velo<-cam00."""
    lines = [(i, ln.split()) for i, ln in enumerate(read_text_file(path=path).splitlines(), start=1) if ln.strip()]
    if len(lines) != 1:
        raise DataError(f"{path}: expected one line of 12 numbers, got {len(lines)} non-empty lines")
    lineno, fields = lines[0]
    if len(fields) != 12:
        raise DataError(f"{path}:{lineno}: expected 12 numbers, got {len(fields)}")
    return _homogeneous(parse_floats(fields, path=path, line=lineno))


@dataclass(frozen=True)
class PerspectiveCalib:
    """One rectified perspective camera of perspective.txt."""

    P_rect: np.ndarray  # (3, 4) projection of rectified camera coordinates
    R_rect: np.ndarray  # (4, 4) unrectified cam -> rectified cam (rotation only)
    width: int
    height: int


def read_perspective(*, path: Path, camera: str = "00") -> PerspectiveCalib:
    entries = _keyed_file(path)
    P = _matrix_entry(path, entries, f"P_rect_{camera}", (3, 4))
    R = np.eye(4)
    R[:3, :3] = _matrix_entry(path, entries, f"R_rect_{camera}", (3, 3))
    size = _matrix_entry(path, entries, f"S_rect_{camera}", (1, 2))[0]
    return PerspectiveCalib(P_rect=P, R_rect=R, width=int(round(size[0])), height=int(round(size[1])))


_FISHEYE_KEYS = {
    "mirror_parameters": ("xi",),
    "distortion_parameters": ("k1", "k2", "p1", "p2"),
    "projection_parameters": ("gamma1", "gamma2", "u0", "v0"),
}


def read_fisheye_yaml(*, path: Path) -> MeiCamera:
    """calibration/image_0{2,3}.yaml: OpenCV YAML. Its `%YAML:1.0` directive is not valid YAML 1.1
    for PyYAML (the colon), so the first line is dropped before `yaml.safe_load`."""
    text = read_text_file(path=path)
    text = re.sub(r"\A%YAML[:\s]\s*1\.\d+[^\n]*\n", "", text)
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise DataError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise DataError(f"{path}: expected a mapping of camera parameters")
    model = doc.get("model_type")
    if model != "MEI":
        raise DataError(f"{path}: model_type must be MEI, got {model!r}")
    values: dict[str, float] = {}
    for section, keys in _FISHEYE_KEYS.items():
        block = doc.get(section)
        if not isinstance(block, dict):
            raise DataError(f"{path}: missing section {section!r}")
        for key in keys:
            v = block.get(key)
            if isinstance(v, str) and _is_float(v):
                v = float(v)  # YAML 1.1 reads `1e-02` (no dot) as a string; OpenCV writes such numbers
            if not isinstance(v, int | float) or isinstance(v, bool) or not np.isfinite(v):
                raise DataError(f"{path}: {section}.{key} must be a number, got {v!r}")
            values[key] = float(v)
    size = {}
    for key in ("image_width", "image_height"):
        v = doc.get(key)
        if not isinstance(v, int) or v <= 0:
            raise DataError(f"{path}: {key} must be a positive integer, got {v!r}")
        size[key] = v
    return MeiCamera(**values, width=size["image_width"], height=size["image_height"])


# --------------------------------------------------------------------------- sensor data


def read_velodyne(*, path: Path) -> np.ndarray:
    """velodyne .bin -> (N, 4) float32 x, y, z, reflectance (Velodyne frame); rows with NaN dropped."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err.__class__.__name__}: {err})") from None
    if len(raw) % 16:
        raise DataError(f"{path}: size {len(raw)} bytes is not a multiple of 16 (float32 x, y, z, reflectance)")
    if not raw:
        raise DataError(f"{path}: empty point cloud")
    points = np.frombuffer(raw, dtype=np.float32).reshape(-1, 4)
    finite = np.isfinite(points).all(axis=1)
    if not finite.any():
        raise DataError(f"{path}: no finite points ({len(points)} rows, all NaN/inf)")
    return np.ascontiguousarray(points[finite])


def read_image(*, path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """PNG/JPEG -> uint8 RGB (H, W, 3). `size` = expected (H, W); a mismatch is a DataError."""
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{path}: cannot decode image")
    if size is not None and bgr.shape[:2] != tuple(size):
        raise DataError(f"{path}: image is {bgr.shape[0]}x{bgr.shape[1]} (HxW), expected {size[0]}x{size[1]}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# --------------------------------------------------------------------------- chains (pure)


def velo_to_world(*, pose: np.ndarray, cam_to_pose: np.ndarray, cam_to_velo: np.ndarray) -> np.ndarray:
    """T_world<-velo = T_world<-imu . T_imu<-cam00 . inv(T_velo<-cam00)."""
    return pose @ cam_to_pose @ np.linalg.inv(cam_to_velo)


def transform(*, points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to the first three columns of (N, >=3) points; other columns kept."""
    out = np.array(points, copy=True)
    xyz = points[:, :3].astype(np.float64)
    out[:, :3] = xyz @ T[:3, :3].T + T[:3, 3]
    return out


def project_perspective(
    *, points_velo: np.ndarray, calib: PerspectiveCalib, cam_to_velo: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Velodyne points -> (uv (N, 2) pixels, centres at integers; inside (N,): in front and within -0.5 .. size - 0.5).

    x = P_rect . R_rect . inv(T_velo<-cam00) . p_velo.
    """
    cam = transform(points=points_velo[:, :3].astype(np.float64), T=calib.R_rect @ np.linalg.inv(cam_to_velo))
    uv, _, inside = perspective_project(points=cam, projection=calib.P_rect, width=calib.width, height=calib.height)
    return uv, inside


# --------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class Kitti360Layout:
    """Paths of one KITTI-360 root (the dataset's own tree)."""

    root: Path

    @property
    def calibration(self) -> Path:
        return self.root / "calibration"

    def sequences(self) -> list[str]:
        """Sequences that have a velodyne folder, sorted. Any name is accepted (synthetic roots)."""
        base = self.root / "data_3d_raw"
        if not base.is_dir():
            raise DataError(f"{base}: folder not found (is {self.root} a KITTI-360 root?)")
        names = sorted(p.name for p in base.iterdir() if (p / "velodyne_points" / "data").is_dir())
        if not names:
            raise DataError(f"{base}: no <sequence>/velodyne_points/data folders")
        return names

    def poses(self, seq: str) -> Path:
        return self.root / "data_poses" / seq / "poses.txt"

    def velodyne_dir(self, seq: str) -> Path:
        return self.root / "data_3d_raw" / seq / "velodyne_points" / "data"

    def velodyne(self, seq: str, frame: int) -> Path:
        return self.velodyne_dir(seq) / f"{frame:010d}.bin"

    def perspective_image(self, seq: str, frame: int, *, camera: str = "00") -> Path:
        return self.root / "data_2d_raw" / seq / f"image_{camera}" / "data_rect" / f"{frame:010d}.png"

    def fisheye_image(self, seq: str, frame: int, *, camera: str) -> Path:
        return self.root / "data_2d_raw" / seq / f"image_{camera}" / "data_rgb" / f"{frame:010d}.png"

    def panorama_image(self, seq: str, frame: int) -> Path:
        """Equirectangular panoramas rendered directly by the synthetic world (not part of KITTI-360)."""
        return self.root / PANORAMA_DIR / seq / f"{frame:010d}.png"


def frames_in(*, folder: Path, suffix: str) -> Iterator[int]:
    """Frame numbers of the `%010d<suffix>` files in a folder (other names ignored)."""
    if not folder.is_dir():
        return
    for p in folder.iterdir():
        if p.suffix == suffix and p.stem.isdigit():
            yield int(p.stem)
