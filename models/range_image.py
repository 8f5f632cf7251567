"""LiDAR range images for LIP-Loc (METHOD.md section 8), as pure functions on tensors.

`range_image` is the spherical projection of one cloud in its sensor frame (x forward, y left,
z up): column from the azimuth (straight ahead = the middle column, left of it = smaller
columns), row from the elevation (+3 deg at the top edge, -25 deg at the bottom edge). Each
pixel keeps its nearest point's range, stored as round(range * 5.1) clipped to 8 bit (50 m ->
255). Pixels no point falls in get EMPTY_VALUE = 0, i.e. read as "no return" the same way a
zero range would; points beyond MAX_RANGE or outside the vertical field of view are dropped.

`lidar_input` turns clouds into what LIP-Loc's LiDAR encoder sees: the range image cropped to
rows 0:32 (the upper beams) and columns 300:600 (the 120-degree front sector), scaled to
[0, 1], replicated to 3 channels, resized bilinearly, antialiased (224 x 224 as published) and
normalised per channel with the ImageNet mean / std, as LIP-Loc feeds both of its ImageNet-initialised
encoders (without it a sparse range image is a near-constant input).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

FOV_UP_DEG = 3.0
FOV_DOWN_DEG = -25.0
HEIGHT, WIDTH = 64, 900
MAX_RANGE = 50.0
RANGE_SCALE = 5.1  # 8-bit value per metre: 50 m * 5.1 = 255
EMPTY_VALUE = 0
CROP_ROWS = (0, 32)
CROP_COLS = (300, 600)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def pixel_of(points: Tensor, *, height: int = HEIGHT, width: int = WIDTH, fov_up_deg: float = FOV_UP_DEG,
             fov_down_deg: float = FOV_DOWN_DEG) -> tuple[Tensor, Tensor, Tensor]:
    """(..., N, 3) points -> (row, col, range), rows/cols as float before flooring.

    col = (1 - azimuth / pi) / 2 * width, row = (fov_up - elevation) / (fov_up - fov_down) * height.
    """
    x, y, z = points.unbind(-1)
    r = torch.linalg.vector_norm(points, dim=-1)
    azimuth = torch.atan2(y, x)
    # r = 0 only for a point at the sensor itself; it is dropped (range 0 is "no return").
    elevation = torch.asin((z / r.clamp_min(1e-12)).clamp(-1.0, 1.0))
    up, down = math.radians(fov_up_deg), math.radians(fov_down_deg)
    col = (1.0 - azimuth / math.pi) * 0.5 * width
    row = (up - elevation) / (up - down) * height
    return row, col, r


def range_image(points: Tensor, *, height: int = HEIGHT, width: int = WIDTH, max_range: float = MAX_RANGE,
                fov_up_deg: float = FOV_UP_DEG, fov_down_deg: float = FOV_DOWN_DEG) -> Tensor:
    """(N, 3+) points (extra columns ignored) -> (height, width) uint8 range image, nearest point per pixel."""
    if points.ndim != 2 or points.shape[-1] < 3:
        raise ValueError(f"points must be (N, 3+), got shape {tuple(points.shape)}")
    xyz = points[:, :3].float()
    row, col, r = pixel_of(xyz, height=height, width=width, fov_up_deg=fov_up_deg, fov_down_deg=fov_down_deg)
    row_i, col_i = torch.floor(row).long(), torch.floor(col).long() % width  # azimuth pi wraps to column 0
    keep = torch.isfinite(r) & (r > 0) & (r <= max_range) & (row_i >= 0) & (row_i < height)
    flat = torch.full((height * width,), math.inf, dtype=torch.float32, device=points.device)
    flat.scatter_reduce_(0, (row_i * width + col_i)[keep], r[keep], reduce="amin")
    value = torch.round(flat * RANGE_SCALE).clamp(0, 255)
    out = torch.where(torch.isfinite(flat), value, torch.full_like(value, EMPTY_VALUE))
    return out.to(torch.uint8).view(height, width)


def lidar_input(points: Tensor, *, size: tuple[int, int] = (224, 224),
                mean: tuple[float, float, float] = IMAGENET_MEAN, std: tuple[float, float, float] = IMAGENET_STD
                ) -> Tensor:
    """(B, N, 3) clouds -> (B, 3, size) normalised LiDAR images (crop, [0, 1], replicate, resize, normalise)."""
    if points.ndim != 3 or points.shape[-1] < 3:
        raise ValueError(f"points must be (B, N, 3+), got shape {tuple(points.shape)}")
    (r0, r1), (c0, c1) = CROP_ROWS, CROP_COLS
    crops = torch.stack([range_image(p)[r0:r1, c0:c1] for p in points]).float() / 255.0  # (B, 32, 300)
    # antialias: a downscale (small presets) averages the sparse returns instead of skipping columns of them.
    resized = F.interpolate(crops.unsqueeze(1), size=tuple(size), mode="bilinear", align_corners=False, antialias=True)
    m = torch.tensor(mean, dtype=resized.dtype, device=resized.device).view(1, 3, 1, 1)
    sd = torch.tensor(std, dtype=resized.dtype, device=resized.device).view(1, 3, 1, 1)
    return (resized.expand(-1, 3, -1, -1) - m) / sd
