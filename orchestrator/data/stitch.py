"""Two MEI fisheyes -> one equirectangular panorama (no official code exists; the paper used FFmpeg).

For every panorama pixel: its ray in the panorama (vehicle) frame, rotated into each fisheye's
camera frame, projected with the MEI model (orchestrator.data.camera); where it lands inside a
fisheye on the valid side that fisheye contributes, with a weight that falls to zero towards the
edge of its coverage so the seams in the front/back overlap are feathered. The remap tables and
weights depend only on the calibration and the output size, so they are computed once
(`build_stitch_maps`) and every frame is two `cv2.remap` calls (`stitch`).

Only rotations are used: the two cameras sit ~0.9 m apart, and no single centre removes that
parallax for near objects; the panorama is taken to be at the rig's centre.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from orchestrator.data.camera import MeiCamera, equirect_rays, mei_project
from orchestrator.data.rig import PANO_TO_POSE
from orchestrator.errors import DataError

FISHEYE_NAMES = ("image_02", "image_03")


@dataclass(frozen=True)
class StitchMaps:
    """Precomputed per-camera remap tables and blend weights for one output size."""

    size: tuple[int, int]  # (H, W) of the panorama
    cameras: tuple[MeiCamera, ...]
    map_x: tuple[np.ndarray, ...]  # (H, W) float32 fisheye column per panorama pixel (-1 where unused)
    map_y: tuple[np.ndarray, ...]
    weights: tuple[np.ndarray, ...]  # (H, W) float32, sum over cameras is 1 where covered, else 0
    blur_sigma: tuple[float, ...]  # Gaussian prefilter of each fisheye against aliasing (0: none)

    @property
    def coverage(self) -> np.ndarray:
        """(H, W) bool: panorama pixels at least one fisheye sees."""
        return np.sum(self.weights, axis=0) > 0


def _feather(mask: np.ndarray, *, width_px: float) -> np.ndarray:
    """Weight rising from 0 at the mask's edge to 1 at `width_px` inside it; the panorama wraps
    around horizontally, so the distance is measured on a copy padded with the opposite side."""
    h, w = mask.shape
    pad = int(np.ceil(width_px)) + 1
    padded = np.concatenate([mask[:, -pad:], mask, mask[:, :pad]], axis=1).astype(np.uint8)
    # Rows above the top / below the bottom are not neighbours (the poles), so no vertical padding.
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[:, pad : pad + w]
    return np.clip(dist / width_px, 0.0, 1.0).astype(np.float32)


def build_stitch_maps(
    *,
    cameras: Sequence[MeiCamera],
    cam_to_pano: Sequence[np.ndarray],
    size: tuple[int, int] = (512, 1024),
    blend_deg: float = 4.0,
    fov_deg: float = 185.0,
) -> StitchMaps:
    """cameras[k] with 4x4 T_pano<-cam_k (rotation used) -> remap tables for a (H, W) panorama.

    blend_deg: width of the feathered band at each camera's coverage edge, in degrees of longitude.
    fov_deg: the lens's field of view. The MEI model stays injective well beyond it (to
    s_z > -1/xi) and the square sensor's corners reach there, but the real images are black
    outside the lens circle, so rays more than fov/2 off the axis are not used.
    """
    h, w = size
    if h <= 0 or w <= 0 or w != 2 * h:
        raise ValueError(f"panorama size must be (H, 2H), got {size=}")
    if len(cameras) != len(cam_to_pano) or not cameras:
        raise ValueError(f"need one transform per camera, got {len(cameras)=} {len(cam_to_pano)=}")
    rays = equirect_rays(height=h, width=w).reshape(-1, 3)  # (H*W, 3) panorama frame
    maps_x, maps_y, raw_weights, sigmas = [], [], [], []
    for cam, T in zip(cameras, cam_to_pano, strict=True):
        rays_cam = rays @ np.asarray(T, dtype=np.float64)[:3, :3]  # R^T applied to each row: pano -> cam
        uv, valid = mei_project(points=rays_cam, cam=cam)
        valid &= rays_cam[:, 2] >= np.cos(np.deg2rad(fov_deg / 2.0))
        valid = valid.reshape(h, w)
        mx = np.where(valid, uv[:, 0].reshape(h, w), -1.0).astype(np.float32)
        my = np.where(valid, uv[:, 1].reshape(h, w), -1.0).astype(np.float32)
        maps_x.append(mx)
        maps_y.append(my)
        raw_weights.append(_feather(valid, width_px=blend_deg / 360.0 * w))
        # Fisheye pixels per panorama pixel near the axis: the MEI scale there is gamma / (1 + xi).
        ratio = (2.0 * np.pi / w) / ((1.0 + cam.xi) / cam.gamma1)
        sigmas.append(0.5 * ratio if ratio > 1.0 else 0.0)
    total = np.sum(raw_weights, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        weights = tuple(np.where(total > 0, wk / total, 0.0).astype(np.float32) for wk in raw_weights)
    return StitchMaps(size=(h, w), cameras=tuple(cameras), map_x=tuple(maps_x), map_y=tuple(maps_y),
                      weights=weights, blur_sigma=tuple(sigmas))


def rig_stitch_maps(
    *, fisheyes: Mapping[str, MeiCamera], cam_to_pose: Mapping[str, np.ndarray], size: tuple[int, int]
) -> StitchMaps:
    """Maps for KITTI-360's image_02 / image_03 given T_imu<-cam, into the vehicle-frame panorama."""
    missing = [n for n in FISHEYE_NAMES if n not in fisheyes or n not in cam_to_pose]
    if missing:
        raise DataError(f"calibration lacks {', '.join(missing)} (fisheye intrinsics or calib_cam_to_pose entry)")
    pose_to_pano = np.linalg.inv(PANO_TO_POSE)
    return build_stitch_maps(
        cameras=[fisheyes[n] for n in FISHEYE_NAMES],
        cam_to_pano=[pose_to_pano @ cam_to_pose[n] for n in FISHEYE_NAMES],
        size=size,
    )


def stitch(*, images: Sequence[np.ndarray], maps: StitchMaps) -> np.ndarray:
    """Fisheye images (uint8 (h, w, 3), one per camera, in `maps.cameras` order) -> uint8 (H, W, 3)."""
    if len(images) != len(maps.cameras):
        raise ValueError(f"expected {len(maps.cameras)} images, got {len(images)}")
    acc = np.zeros((*maps.size, 3), dtype=np.float32)
    for img, cam, mx, my, wk, sigma in zip(images, maps.cameras, maps.map_x, maps.map_y, maps.weights,
                                           maps.blur_sigma, strict=True):
        if img.shape[:2] != (cam.height, cam.width):
            raise ValueError(f"fisheye image is {img.shape[:2]}, calibration says {(cam.height, cam.width)}")
        src = cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0 else img
        sampled = cv2.remap(src, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=0)
        acc += sampled.astype(np.float32) * wk[..., None]
    return np.clip(np.rint(acc), 0, 255).astype(np.uint8)
