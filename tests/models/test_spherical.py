from __future__ import annotations

import math

import pytest
import torch

from models.spherical import SphereConv2d, SphericalStem, sphere_sampling_grid, sphere_tap_angles

H, W = 32, 64


def _pixel_offsets(*, stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Tap offsets from their output centre in input pixels: (rows south, columns east)."""
    lat, lon = sphere_tap_angles(height=H, width=W, kernel_size=3, stride=stride)
    lat_c, lon_c = lat[:, :, 1:2, 1:2], lon[:, :, 1:2, 1:2]
    dlon = torch.remainder(lon - lon_c + math.pi, 2 * math.pi) - math.pi
    return -(lat - lat_c) / (math.pi / H), dlon / (2 * math.pi / W)


def test_taps_near_the_equator_form_a_regular_grid() -> None:
    rows, cols = _pixel_offsets()
    regular = torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64)
    eq = H // 2  # the centre row sits half a pixel from the equator
    assert torch.allclose(rows[eq], regular.view(3, 1).expand(3, 3), atol=0.01)
    assert torch.allclose(cols[eq], regular.view(1, 3).expand(3, 3), atol=0.01)


def test_taps_spread_in_longitude_towards_the_poles() -> None:
    _, cols = _pixel_offsets()
    # One tap east of the centre covers more longitude the closer it is to a pole (1 / cos(lat)).
    east = cols[:, 0, 1, 2]
    assert east[0] > 5 * east[H // 2]
    assert torch.all(east[: H // 2 - 1] > east[1 : H // 2])


def test_longitude_wraps_into_range() -> None:
    lat, lon = sphere_tap_angles(height=H, width=W, kernel_size=3, stride=1)
    assert lon.min() >= -math.pi and lon.max() < math.pi
    assert lat.abs().max() <= math.pi / 2
    # The west tap of the first column lies beyond the seam, i.e. at the far east of the image.
    assert lon[H // 2, 0, 1, 0] > math.pi - 2 * (2 * math.pi / W)


def test_sampling_grid_shape_and_range() -> None:
    grid = sphere_sampling_grid(height=H, width=W, kernel_size=3, stride=2)
    assert grid.shape == (1, 3 * H // 2, 3 * W // 2, 2)
    assert grid.abs().max() <= 1.0


def test_constant_image_gives_constant_output() -> None:
    torch.manual_seed(0)
    conv = SphereConv2d(in_channels=2, out_channels=4, input_size=(H, W), stride=2)
    out = conv(torch.full((1, 2, H, W), 0.7))
    assert out.shape == (1, 4, H // 2, W // 2)
    flat = out.flatten(2)
    assert torch.allclose(flat, flat[..., :1].expand_as(flat), atol=1e-5)


def test_rolling_in_longitude_rolls_the_output() -> None:
    # Exact equivariance under a rotation about the polar axis needs the seam to wrap.
    torch.manual_seed(0)
    conv = SphereConv2d(in_channels=1, out_channels=3, input_size=(H, W), stride=1)
    x = torch.randn(1, 1, H, W)
    shift = 5
    out, out_rolled = conv(x), conv(torch.roll(x, shifts=shift, dims=-1))
    assert torch.allclose(torch.roll(out, shifts=shift, dims=-1), out_rolled, atol=1e-4)


def test_wrong_input_size_is_rejected() -> None:
    conv = SphereConv2d(in_channels=1, out_channels=1, input_size=(H, W))
    with pytest.raises(ValueError, match="built for input"):
        conv(torch.zeros(1, 1, H, W + 2))


def test_stem_reaches_the_token_grid_and_pools() -> None:
    stem = SphericalStem(image_size=(64, 128), patch_size=8, dim=32, pool_grid=None)
    assert stem(torch.randn(2, 3, 64, 128)).shape == (2, 8 * 16, 32)
    pooled = SphericalStem(image_size=(64, 128), patch_size=8, dim=32, pool_grid=(4, 4))
    assert pooled.grid_size == (4, 4)
    assert pooled(torch.randn(2, 3, 64, 128)).shape == (2, 16, 32)
    with pytest.raises(ValueError, match="power of 2"):
        SphericalStem(image_size=(48, 96), patch_size=12, dim=32, pool_grid=None)
