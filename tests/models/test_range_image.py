from __future__ import annotations

import math

import pytest
import torch

from models.range_image import (
    EMPTY_VALUE,
    HEIGHT,
    IMAGENET_MEAN,
    IMAGENET_STD,
    WIDTH,
    lidar_input,
    pixel_of,
    range_image,
)


def _pts(*rows: tuple[float, float, float]) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float32)


def test_point_straight_ahead_at_10m_lands_in_the_middle_column_at_the_horizon_row() -> None:
    img = range_image(_pts((10.0, 0.0, 0.0)))
    assert img.shape == (HEIGHT, WIDTH) and img.dtype == torch.uint8
    # column: azimuth 0 -> W / 2 = 450; row: (3 deg - 0) / 28 deg * 64 = 6.86 -> 6; value 10 * 5.1 = 51
    assert img[6, 450] == 51
    assert int((img != EMPTY_VALUE).sum()) == 1


def test_empty_pixels_get_the_documented_value() -> None:
    assert EMPTY_VALUE == 0
    img = range_image(torch.zeros(0, 3))
    assert torch.equal(img, torch.full((HEIGHT, WIDTH), EMPTY_VALUE, dtype=torch.uint8))


def test_nearest_point_wins_in_either_order() -> None:
    near, far = (10.0, 0.0, 0.0), (30.0, 0.0, 0.0)  # same direction, same pixel
    for order in ((near, far), (far, near)):
        img = range_image(_pts(*order))
        assert img[6, 450] == 51  # round(10 * 5.1), not round(30 * 5.1) = 153


def test_left_is_a_smaller_column_and_elevation_sets_the_row() -> None:
    # 45 deg to the left (+y): column (1 - 0.25) / 2 * 900 = 337.5 -> 337
    img = range_image(_pts((10.0, 10.0, 0.0)))
    assert img[6, 337] == round(math.sqrt(200) * 5.1)
    # -25 deg + a hair is the bottom row; +3 deg - a hair is the top row
    r = 20.0
    for elev_deg, row in ((-24.9, HEIGHT - 1), (2.9, 0)):
        e = math.radians(elev_deg)
        img = range_image(_pts((r * math.cos(e), 0.0, r * math.sin(e))))
        assert img[row, 450] == 102


def test_out_of_range_and_out_of_fov_points_are_dropped_and_50m_is_255() -> None:
    img = range_image(_pts((50.0, 0.0, 0.0), (60.0, 1.0, 0.0), (10.0, 0.0, 5.0), (0.0, 0.0, 0.0)))
    assert img[6, 450] == 255
    assert int((img != EMPTY_VALUE).sum()) == 1  # 60 m beyond max range; 26.6 deg up above the fov; origin


def test_pixel_of_is_vectorised_over_batches() -> None:
    row, col, r = pixel_of(torch.tensor([[[10.0, 0.0, 0.0], [0.0, -10.0, 0.0]]]))
    torch.testing.assert_close(col, torch.tensor([[450.0, 675.0]]))
    torch.testing.assert_close(r, torch.tensor([[10.0, 10.0]]))
    torch.testing.assert_close(row, torch.full((1, 2), 3 / 28 * 64))


def test_lidar_input_crops_the_front_upper_sector_and_replicates_channels() -> None:
    # straight ahead (in the crop) and straight behind (column 0: outside the 300:600 crop)
    pts = _pts((10.0, 0.0, 0.0), (-10.0, 0.0, 0.0)).unsqueeze(0)
    raw = lidar_input(pts, size=(32, 300), mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0))  # identity resize
    assert raw.shape == (1, 3, 32, 300)
    assert torch.equal(raw[:, 0], raw[:, 1]) and torch.equal(raw[:, 0], raw[:, 2])
    assert torch.nonzero(raw[0, 0]).tolist() == [[6, 150]]
    assert raw[0, 0, 6, 150].item() == pytest.approx(51 / 255)
    x = lidar_input(pts, size=(32, 300))  # ImageNet normalisation per channel
    for c, (m, s) in enumerate(zip(IMAGENET_MEAN, IMAGENET_STD, strict=True)):
        assert x[0, c, 6, 150].item() == pytest.approx((51 / 255 - m) / s, abs=1e-5)
        assert x[0, c, 0, 0].item() == pytest.approx((EMPTY_VALUE - m) / s, abs=1e-5)
    assert lidar_input(pts).shape == (1, 3, 224, 224)


def test_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match="points must be"):
        range_image(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="points must be"):
        lidar_input(torch.zeros(4, 3))
