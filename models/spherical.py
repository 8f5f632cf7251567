"""SphereNet-style distortion-aware convolution on equirectangular images (METHOD.md section 5).

Each output location places its k x k kernel taps on the tangent plane of the sphere at that
location and maps them back with the inverse gnomonic projection; the taps are gathered with
`grid_sample` into a (k*H_out, k*W_out) image and an ordinary convolution with stride = kernel
size turns every k x k block into one output value. Longitude wraps around the panorama seam.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def sphere_tap_angles(
    *, height: int, width: int, kernel_size: int = 3, stride: int = 1, dtype: torch.dtype = torch.float64
) -> tuple[Tensor, Tensor]:
    """(lat, lon) in radians of every kernel tap, each (H_out, W_out, k, k).

    The input is an equirectangular image of `height` x `width` pixels covering latitude
    [pi/2, -pi/2] (top to bottom) and longitude [-pi, pi) (left to right); tap offsets are one
    input pixel apart on the tangent plane. Output centres sit at the middle of each stride
    cell, which keeps the sampling symmetric about the equator and the seam.
    """
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be odd and positive, got {kernel_size=}")
    if stride < 1 or height < stride or width < stride:
        raise ValueError(f"stride must be in [1, min(height, width)], got {stride=} for {height}x{width}")
    h_out, w_out = height // stride, width // stride
    dlat, dlon = math.pi / height, 2 * math.pi / width
    # Continuous input pixel coordinates of the output centres (pixel i covers [i, i+1)).
    rows = torch.arange(h_out, dtype=dtype) * stride + stride / 2
    cols = torch.arange(w_out, dtype=dtype) * stride + stride / 2
    lat_c = (0.5 - rows / height) * math.pi  # (H_out,)
    lon_c = (cols / width - 0.5) * 2 * math.pi  # (W_out,)
    half = kernel_size // 2
    offs = torch.arange(-half, half + 1, dtype=dtype)
    # Tap (a, b): a = row offset (down is positive, i.e. southward), b = column offset (east).
    i = offs.view(1, -1)  # longitude steps, varies along the kernel's columns
    j = -offs.view(-1, 1)  # latitude steps: row offset +1 means one pixel south
    x = torch.tan(i * dlon).expand(kernel_size, kernel_size)
    y = torch.tan(j * dlat) / torch.cos(i * dlon)
    rho = torch.sqrt(x * x + y * y)
    nu = torch.atan(rho)
    # At the centre tap rho = 0 and y / rho is 0/0; its limit contributes nothing, so use 0.
    safe_rho = torch.where(rho > 0, rho, torch.ones_like(rho))
    y_over_rho = torch.where(rho > 0, y / safe_rho, torch.zeros_like(rho))
    lat_c4 = lat_c.view(-1, 1, 1, 1)
    sin_c, cos_c = torch.sin(lat_c4), torch.cos(lat_c4)
    sin_lat = torch.cos(nu) * sin_c + y_over_rho * torch.sin(nu) * cos_c
    # Rounding can push |sin| a hair above 1 next to the poles; asin would return NaN there.
    lat = torch.asin(sin_lat.clamp(-1.0, 1.0)).expand(h_out, w_out, kernel_size, kernel_size)
    dlon_tap = torch.atan2(x * torch.sin(nu), rho * cos_c * torch.cos(nu) - y * sin_c * torch.sin(nu))
    lon = lon_c.view(1, -1, 1, 1) + dlon_tap  # (H_out, W_out, k, k)
    lon = torch.remainder(lon + math.pi, 2 * math.pi) - math.pi  # wrap into [-pi, pi)
    return lat.contiguous(), lon.contiguous()


def sphere_sampling_grid(*, height: int, width: int, kernel_size: int = 3, stride: int = 1) -> Tensor:
    """`grid_sample` grid (1, k*H_out, k*W_out, 2) for an input padded by one column each side.

    The input must be padded circularly by one column on the left and the right (see
    `SphereConv2d`), so that a tap between the last and the first column interpolates across
    the seam; coordinates follow `align_corners=False`.
    """
    lat, lon = sphere_tap_angles(height=height, width=width, kernel_size=kernel_size, stride=stride)
    h_out, w_out, k, _ = lat.shape
    col = (lon / (2 * math.pi) + 0.5) * width  # continuous, in [0, W) on the unpadded image
    row = (0.5 - lat / math.pi) * height  # in [0, H]
    x = (col + 1.0) / (width + 2) * 2 - 1  # +1: the circular pad column on the left
    y = row / height * 2 - 1
    grid = torch.stack([x, y], dim=-1)  # (H_out, W_out, k, k, 2)
    # Lay the k x k taps of each output location out as one k x k block of the sampled image.
    grid = grid.permute(0, 2, 1, 3, 4).reshape(h_out * k, w_out * k, 2)
    return grid.unsqueeze(0).float()


def gather_taps(x: Tensor, grid: Tensor) -> Tensor:
    """(B, C, H, W) -> (B, C, k*H_out, k*W_out): the spherical taps of `sphere_sampling_grid`'s grid,
    each output location's k x k taps as one block (what SphereConv2d and a spherical max-pool reduce)."""
    x = torch.cat([x[..., -1:], x, x[..., :1]], dim=-1)  # circular longitude padding
    grid = grid.to(dtype=x.dtype).expand(x.shape[0], -1, -1, -1)
    # border: latitudes never leave [-pi/2, pi/2]; this only guards the half pixel at the poles.
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


class SphereConv2d(nn.Module):
    """A k x k convolution whose taps follow the sphere, for a fixed input size."""

    def __init__(
        self,
        *,
        in_channels: int,
        out_channels: int,
        input_size: tuple[int, int],
        kernel_size: int = 3,
        stride: int = 1,
        bias: bool = True,
    ) -> None:
        super().__init__()
        self.input_size = tuple(input_size)
        self.output_size = (input_size[0] // stride, input_size[1] // stride)
        self.kernel_size = kernel_size
        # Derived from the geometry, not learned: kept out of state dicts.
        grid = sphere_sampling_grid(height=input_size[0], width=input_size[1], kernel_size=kernel_size, stride=stride)
        self.register_buffer("grid", grid, persistent=False)
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=kernel_size, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        if tuple(x.shape[-2:]) != self.input_size:
            raise ValueError(f"SphereConv2d built for input {self.input_size}, got {tuple(x.shape[-2:])}")
        return self.conv(gather_taps(x, self.grid))  # (B, C_out, H_out, W_out)


class SphericalStem(nn.Module):
    """Hybrid ViT tokenizer: 3x3 spherical convs (BN, ReLU), stride 2 until the token grid.

    Channels double per stage and end at `dim`; a 1x1 projection (as in timm's hybrid embed)
    gives the tokens, optionally average-pooled to `pool_grid` (the [code] 14 x 14).
    """

    def __init__(
        self, *, image_size: tuple[int, int], patch_size: int, dim: int, pool_grid: tuple[int, int] | None
    ) -> None:
        super().__init__()
        stages = int(round(math.log2(patch_size)))
        if 2**stages != patch_size:
            raise ValueError(f"the spherical stem halves the grid per stage: patch_size must be a power of 2, got {patch_size=}")
        widths = [max(dim // 2 ** (stages - 1 - s), 8) for s in range(stages)]
        layers: list[nn.Module] = []
        size, c_in = tuple(image_size), 3
        for c_out in widths:
            conv = SphereConv2d(in_channels=c_in, out_channels=c_out, input_size=size, stride=2, bias=False)
            layers += [conv, nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
            size, c_in = conv.output_size, c_out
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c_in, dim, kernel_size=1)
        self.pool_grid = tuple(pool_grid) if pool_grid is not None else None
        self.grid_size: tuple[int, int] = self.pool_grid or size

    def forward(self, image: Tensor) -> Tensor:
        x = self.proj(self.convs(image))  # (B, D, h, w)
        if self.pool_grid is not None:
            x = F.adaptive_avg_pool2d(x, self.pool_grid)
        return x.flatten(2).transpose(1, 2)  # (B, h*w, D)
