"""Camera models as pure numpy functions: MEI (unified omnidirectional), equirectangular, pinhole.

Pixel convention everywhere: continuous coordinates with the centre of pixel (col, row) at
(col, row), the same as OpenCV's `cv2.remap` maps and the MEI calibration's (u0, v0).

Frames:
- MEI / pinhole camera frames: x right, y down, z along the optical axis (OpenCV).
- Equirectangular panoramas live in the vehicle frame: x forward, y left, z up. KITTI-360's
  IMU/pose frame is x forward, y RIGHT, z DOWN (see calib_cam_to_pose.txt: camera y, which points
  down, maps to IMU +z), so vehicle = IMU rotated by pi about x: `rig.IMU_TO_VEHICLE` =
  diag(1, -1, -1). Rays for a panorama pixel: ray_imu = IMU_TO_VEHICLE[:3, :3].T @ ray_vehicle.
  Longitude is measured from +x towards +y (counter-clockwise seen from above), latitude from
  the horizontal plane towards +z. The centre column looks forward (lon = 0), columns run from
  lon = +pi (behind, via the left side) at the left edge to lon = -pi at the right edge, so the
  panorama reads left -> forward -> right like a human view; row 0 is the top (lat = +pi/2).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MeiCamera:
    """Intrinsics of the MEI model (Mei & Rives 2007) as written in KITTI-360's image_0{2,3}.yaml."""

    width: int
    height: int
    xi: float  # mirror parameter: the unit sphere is projected from (0, 0, -xi)
    k1: float  # radial distortion on the normalised plane
    k2: float
    p1: float  # tangential distortion (Brown); KITTI-360's own script ignores it (< 1 px)
    p2: float
    gamma1: float  # generalised focal lengths (pixels)
    gamma2: float
    u0: float  # principal point (pixels)
    v0: float

    def scaled(self, *, factor: float) -> MeiCamera:
        """The same camera rendered at `factor` times the resolution (distortion is unitless).

        With pixel centres at integer coordinates, a pixel edge at -0.5 must stay at -0.5:
        u' = factor * (u + 0.5) - 0.5.
        """
        if factor <= 0:
            raise ValueError(f"scale factor must be positive, got {factor=}")
        return replace(
            self,
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
            gamma1=self.gamma1 * factor,
            gamma2=self.gamma2 * factor,
            u0=factor * (self.u0 + 0.5) - 0.5,
            v0=factor * (self.v0 + 0.5) - 0.5,
        )


def _distort(*, x: FloatArray, y: FloatArray, cam: MeiCamera, tangential: bool) -> tuple[FloatArray, FloatArray]:
    r2 = x * x + y * y
    radial = 1.0 + cam.k1 * r2 + cam.k2 * r2 * r2
    xd, yd = x * radial, y * radial
    if tangential:
        xy = x * y
        xd = xd + 2.0 * cam.p1 * xy + cam.p2 * (r2 + 2.0 * x * x)
        yd = yd + 2.0 * cam.p2 * xy + cam.p1 * (r2 + 2.0 * y * y)
    return xd, yd


def mei_project(
    *, points: ArrayLike, cam: MeiCamera, tangential: bool = True
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Points (N, 3) in the camera frame -> pixels (N, 2) and a validity mask (N,).

    Valid = the ray lies on the injective side of the unified model (s_z > -1/xi: beyond it the
    projection folds back onto itself) and lands inside the image (pixel edges at -0.5 and
    size - 0.5). Invalid pixels are still returned (NaN for the origin) so shapes stay fixed.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    norm = np.linalg.norm(p, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = p / norm[:, None]
        denom = s[:, 2] + cam.xi
        x, y = s[:, 0] / denom, s[:, 1] / denom
    xd, yd = _distort(x=x, y=y, cam=cam, tangential=tangential)
    uv = np.stack([cam.gamma1 * xd + cam.u0, cam.gamma2 * yd + cam.v0], axis=1)
    # xi > 1 for both KITTI-360 fisheyes; for xi <= 1 the fold is behind the sphere and -1/xi <= -1.
    fold = -1.0 / cam.xi if cam.xi > 1.0 else -1.0
    valid = (
        (norm > 0)
        & (s[:, 2] > fold)
        & (uv[:, 0] >= -0.5)
        & (uv[:, 0] <= cam.width - 0.5)
        & (uv[:, 1] >= -0.5)
        & (uv[:, 1] <= cam.height - 0.5)
    )
    return uv, valid


def mei_unproject(
    *, pixels: ArrayLike, cam: MeiCamera, tangential: bool = True, iterations: int = 20
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Pixels (N, 2) -> unit rays (N, 3) in the camera frame and a validity mask (N,).

    The distortion is inverted with Newton's method on the 2x2 system (it converges in a few
    steps from the distorted point because the distortion is mild near the axis and monotonic);
    the undistorted point is lifted onto the unit sphere in closed form. Invalid = outside the
    lifted disc r^2 <= 1/(xi^2 - 1) or Newton did not converge; those rays are NaN.
    """
    uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    xd = (uv[:, 0] - cam.u0) / cam.gamma1
    yd = (uv[:, 1] - cam.v0) / cam.gamma2
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        fx, fy = _distort(x=x, y=y, cam=cam, tangential=tangential)
        ex, ey = fx - xd, fy - yd
        r2 = x * x + y * y
        radial = 1.0 + cam.k1 * r2 + cam.k2 * r2 * r2
        dradial = 2.0 * cam.k1 + 4.0 * cam.k2 * r2  # d(radial)/d(x) = dradial * x
        j11 = radial + x * x * dradial
        j12 = x * y * dradial
        j21 = j12
        j22 = radial + y * y * dradial
        if tangential:
            j11 = j11 + 2.0 * cam.p1 * y + 6.0 * cam.p2 * x
            j12 = j12 + 2.0 * cam.p1 * x + 2.0 * cam.p2 * y
            j21 = j21 + 2.0 * cam.p2 * y + 2.0 * cam.p1 * x
            j22 = j22 + 2.0 * cam.p2 * x + 6.0 * cam.p1 * y
        det = j11 * j22 - j12 * j21
        with np.errstate(invalid="ignore", divide="ignore"):
            x = x - (j22 * ex - j12 * ey) / det
            y = y - (-j21 * ex + j11 * ey) / det
        # Quadratic convergence: stop once every residual is far below the final tolerance.
        if not np.any(np.abs(ex) + np.abs(ey) > 1e-13):
            break
    fx, fy = _distort(x=x, y=y, cam=cam, tangential=tangential)
    converged = np.hypot(fx - xd, fy - yd) < 1e-9
    r2 = x * x + y * y
    disc = 1.0 + (1.0 - cam.xi * cam.xi) * r2
    valid = converged & (disc >= 0) & np.isfinite(r2)
    with np.errstate(invalid="ignore"):
        # (s_z + xi) = lam solves lam^2 (1 + r^2) - 2 xi lam + xi^2 - 1 = 0; the + root is the
        # injective branch (s_z > -1/xi).
        lam = (cam.xi + np.sqrt(np.where(valid, disc, np.nan))) / (1.0 + r2)
    rays = np.stack([x * lam, y * lam, lam - cam.xi], axis=1)
    rays[~valid] = np.nan
    return rays, valid


def equirect_pixel_to_ray(*, pixels: ArrayLike, height: int, width: int) -> FloatArray:
    """Panorama pixels (N, 2) as (col, row) -> unit rays (N, 3) in the vehicle frame (x fwd, y left, z up)."""
    uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    lon = np.pi - 2.0 * np.pi * (uv[:, 0] + 0.5) / width
    lat = 0.5 * np.pi - np.pi * (uv[:, 1] + 0.5) / height
    cos_lat = np.cos(lat)
    return np.stack([cos_lat * np.cos(lon), cos_lat * np.sin(lon), np.sin(lat)], axis=1)


def equirect_ray_to_pixel(*, rays: ArrayLike, height: int, width: int) -> FloatArray:
    """Rays (N, 3) in the vehicle frame (any length > 0) -> panorama pixels (N, 2) as (col, row).

    Columns lie in [-0.5, width - 0.5): the seam behind the vehicle (lon = +-pi) maps to the left
    edge; callers that sample must wrap columns modulo width.
    """
    r = np.asarray(rays, dtype=np.float64).reshape(-1, 3)
    lon = np.arctan2(r[:, 1], r[:, 0])
    lat = np.arctan2(r[:, 2], np.hypot(r[:, 0], r[:, 1]))
    col = (np.pi - lon) / (2.0 * np.pi) * width - 0.5
    col = np.where(col >= width - 0.5, col - width, col)  # lon = -pi exactly: same seam as +pi
    row = (0.5 * np.pi - lat) / np.pi * height - 0.5
    return np.stack([col, row], axis=1)


def equirect_rays(*, height: int, width: int) -> FloatArray:
    """Unit rays (height, width, 3) of every panorama pixel centre, vehicle frame."""
    cols, rows = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([cols.ravel(), rows.ravel()], axis=1)
    return equirect_pixel_to_ray(pixels=pix, height=height, width=width).reshape(height, width, 3)


def mei_rays(*, cam: MeiCamera, tangential: bool = True) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Unit rays (height, width, 3) of every fisheye pixel centre (NaN where invalid) and the mask."""
    cols, rows = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    pix = np.stack([cols.ravel(), rows.ravel()], axis=1)
    rays, valid = mei_unproject(pixels=pix, cam=cam, tangential=tangential)
    return rays.reshape(cam.height, cam.width, 3), valid.reshape(cam.height, cam.width)


def perspective_project(
    *, points: ArrayLike, projection: ArrayLike, width: int | None = None, height: int | None = None
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Points (N, 3) in the (rectified) camera frame and a 3x4 (or 3x3) matrix -> pixels (N, 2), depth (N,), valid.

    Valid = in front of the camera (depth > 0) and, when width/height are given, inside the image.
    For KITTI-360's image_00: points_cam = R_rect_00 . inv(T_velo<-cam0) . p_velo, projection = P_rect_00.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    m = np.asarray(projection, dtype=np.float64)
    if m.shape == (3, 3):
        m = np.hstack([m, np.zeros((3, 1))])
    if m.shape != (3, 4):
        raise ValueError(f"projection must be 3x4 or 3x3, got shape {m.shape}")
    h = p @ m[:, :3].T + m[:, 3]
    depth = h[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        uv = h[:, :2] / depth[:, None]
    valid = depth > 0
    if width is not None:
        valid &= (uv[:, 0] >= -0.5) & (uv[:, 0] <= width - 0.5)
    if height is not None:
        valid &= (uv[:, 1] >= -0.5) & (uv[:, 1] <= height - 0.5)
    return uv, depth, valid


def transform_points(*, transform: ArrayLike, points: ArrayLike) -> FloatArray:
    """Apply a 4x4 (or 3x4) rigid transform T to points (N, 3): p' = R p + t."""
    t = np.asarray(transform, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return p @ t[:3, :3].T + t[:3, 3]
