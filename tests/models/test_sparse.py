"""The pure-torch sparse convolution against dense conv3d, and the voxeliser / projection on hand-built cases."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from models.sparse import SparseConv3d, SparseVoxels, SubMConv3d, output_shape
from models.voxels import grid_shape, project_to_image, voxelize


def _random_sparse(*, batch: int, shape: tuple[int, int, int], channels: int, active: int, seed: int) -> SparseVoxels:
    g = torch.Generator().manual_seed(seed)
    z, y, x = shape
    cells = torch.randperm(batch * z * y * x, generator=g)[:active]
    coords = torch.stack([cells // (z * y * x), (cells // (y * x)) % z, (cells // x) % y, cells % x], dim=1)
    feats = torch.randn(active, channels, generator=g, dtype=torch.float64)
    return SparseVoxels(features=feats, coords=coords, shape=shape, batch_size=batch)


def _grads(fn, *tensors):
    out = fn()
    w = torch.randn(out.shape, generator=torch.Generator().manual_seed(9), dtype=out.dtype)
    return torch.autograd.grad((out * w).sum(), tensors)


@pytest.mark.parametrize(("kernel", "stride", "padding", "shape"), [
    (3, 2, 1, (7, 6, 5)), ((1, 1, 3), (1, 1, 2), 0, (4, 5, 7)), (3, (1, 1, 2), 1, (5, 5, 8)), (3, 1, 1, (5, 4, 6)),
])
def test_strided_sparse_conv_equals_dense_conv3d_forward_and_backward(kernel, stride, padding, shape) -> None:
    x = _random_sparse(batch=2, shape=shape, channels=3, active=40, seed=1)
    feats = x.features.clone().requires_grad_(True)
    x = x.replace(feats)
    conv = SparseConv3d(in_channels=3, out_channels=4, kernel_size=kernel, stride=stride, padding=padding).double()
    y = conv(x)
    assert y.shape == output_shape(shape, kernel=conv.kernel, stride=conv.stride, padding=conv.padding)
    dense_in = x.dense()
    ref = F.conv3d(dense_in, conv.dense_weight(), stride=conv.stride, padding=conv.padding)
    torch.testing.assert_close(y.dense(), ref, atol=1e-5, rtol=0)
    # every reachable site is an output: outside them the dense result is exactly 0
    mask = torch.zeros_like(ref[:, :1], dtype=torch.bool)
    b, cz, cy, cx = y.coords.unbind(1)
    mask[b, 0, cz, cy, cx] = True
    reach = F.conv3d(x.replace(torch.ones(len(x.coords), 1, dtype=torch.float64)).dense(),
                     torch.ones(1, 1, *conv.kernel, dtype=torch.float64), stride=conv.stride, padding=conv.padding) > 0
    assert torch.equal(mask, reach)
    g_sparse = _grads(lambda: conv(x).dense(), feats, conv.weight)
    g_dense = _grads(lambda: F.conv3d(x.dense(), conv.dense_weight(), stride=conv.stride, padding=conv.padding),
                     feats, conv.weight)
    for a, b_ in zip(g_sparse, g_dense, strict=True):
        torch.testing.assert_close(a, b_, atol=1e-5, rtol=0)


def test_submanifold_conv_equals_dense_conv3d_at_the_active_sites() -> None:
    x = _random_sparse(batch=2, shape=(6, 5, 7), channels=2, active=30, seed=2)
    feats = x.features.clone().requires_grad_(True)
    x = x.replace(feats)
    conv = SubMConv3d(in_channels=2, out_channels=3, kernel_size=3).double()
    y = conv(x)
    assert torch.equal(y.coords, x.coords)  # the active set does not dilate
    ref = F.conv3d(x.dense(), conv.dense_weight(), padding=1)
    b, cz, cy, cx = x.coords.unbind(1)
    torch.testing.assert_close(y.features, ref[b, :, cz, cy, cx], atol=1e-5, rtol=0)

    def dense_at_sites():
        return F.conv3d(x.dense(), conv.dense_weight(), padding=1)[b, :, cz, cy, cx]

    for a, b_ in zip(_grads(lambda: conv(x).features, feats, conv.weight),
                     _grads(dense_at_sites, feats, conv.weight), strict=True):
        torch.testing.assert_close(a, b_, atol=1e-5, rtol=0)


def test_sparse_conv_parameter_count_is_a_bias_free_conv3d() -> None:
    conv = SparseConv3d(in_channels=16, out_channels=32, kernel_size=3, stride=2)
    assert sum(p.numel() for p in conv.parameters()) == 27 * 16 * 32
    with pytest.raises(ValueError, match="odd kernel"):
        SubMConv3d(in_channels=1, out_channels=1, kernel_size=2)


def test_voxelize_hand_built_cloud() -> None:
    pts = torch.tensor([
        [0.5, 0.5, 0.5],    # voxel A (cell 0,0,0): first point
        [1.5, 0.2, 0.1],    # voxel B (x cell 1)
        [0.1, 0.9, 0.2],    # voxel A again
        [0.7, 0.3, 0.9],    # voxel A: over max_points=2, dropped
        [-0.1, 0.0, 0.0],   # outside the range (x < 0), dropped
        [3.9, 1.9, 1.9],    # voxel C: last cell of the grid
        [4.0, 0.0, 0.0],    # x = 4 is outside [0, 4)
        [float("nan"), 0.0, 0.0],
    ])
    v = voxelize(pts, voxel_size=(1.0, 1.0, 1.0), point_range=(0.0, 0.0, 0.0, 4.0, 2.0, 2.0), max_points=2,
                 max_voxels=10)
    assert grid_shape(voxel_size=(1.0, 1.0, 1.0), point_range=(0.0, 0.0, 0.0, 4.0, 2.0, 2.0)) == (2, 2, 4)
    assert v.coords.tolist() == [[0, 0, 0], [0, 0, 1], [1, 1, 3]]  # (z, y, x), in order of arrival
    assert v.voxel_of.tolist() == [0, 1, 0, 2]
    torch.testing.assert_close(v.points, pts[[0, 1, 2, 5]])
    torch.testing.assert_close(v.centres, torch.tensor([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [3.5, 1.5, 1.5]]))
    capped = voxelize(pts, voxel_size=(1.0, 1.0, 1.0), point_range=(0.0, 0.0, 0.0, 4.0, 2.0, 2.0), max_points=2,
                      max_voxels=2)
    assert capped.coords.tolist() == [[0, 0, 0], [0, 0, 1]] and capped.voxel_of.tolist() == [0, 1, 0]


def test_grid_of_the_papers_ranges() -> None:
    assert grid_shape(voxel_size=(0.75,) * 3, point_range=(0, -25, -25, 50, 25, 25)) == (67, 67, 67)
    assert grid_shape(voxel_size=(0.4, 0.4, 0.2), point_range=(0, -22, -4, 44, 22, 18)) == (110, 110, 110)


def test_project_to_image_hand_built() -> None:
    # fx = fy = 0.5 (normalised), centre in the middle; a 4 x 8 grid
    k = (0.5, 0.5, 0.5, 0.5)
    pts = torch.tensor([
        [10.0, 0.0, 0.0],    # straight ahead: the centre (u = 4, v = 2)
        [10.0, 10.0, 0.0],   # 45 deg left: x_cam = -10 -> u = (0.5 * -1 + 0.5) * 8 = 0
        [10.0, 0.0, -10.0],  # below: y_cam = 10 -> v = (0.5 + 0.5) * 4 = 4, just outside
        [-5.0, 0.0, 0.0],    # behind the camera
    ])
    cells, depth, inside = project_to_image(pts, intrinsics=k, grid=(4, 8))
    assert inside.tolist() == [True, True, False, False]
    assert cells[:2].tolist() == [[2, 4], [2, 0]]
    torch.testing.assert_close(depth, torch.tensor([10.0, 10.0, 10.0, -5.0]))
    assert math.isclose(float(depth[0]), 10.0)
