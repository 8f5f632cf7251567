"""Seeded regression values: NetVLAD, NetVLAD-Loupe and the tiny model's descriptors.

The numbers below were computed once (at commit 0569073's code, torch 2.x on CPU, float32,
OMP_NUM_THREADS=1) by running exactly the code of each test and printing the outputs with
numpy's array2string(precision=7). They pin the seed -> weights mapping (the order in which
modules draw their initial values) and the forward arithmetic: a refactor that changes either
shows up here. Tolerance 2e-5 absolute: float32 reductions reordered by another thread count
or kernel move these unit-vector entries by ~1e-7.
"""

from __future__ import annotations

import pytest
import torch

from models.config import ModelConfig
from models.i2ploc import build_model
from models.netvlad import NetVLAD

ATOL = 2e-5

NETVLAD = {
    "netvlad": (
        [[-0.0806753, 0.378509, -0.0871219, 0.5683271, -0.1775483, -0.3360459, 0.6112587, 0.0393574],
         [-0.536877, 0.1366103, -0.0249492, 0.4185845, -0.230069, 0.0153304, 0.6734538, 0.1027539]],
        [[0.029279, 0.8096125, 0.0941124, 0.0669962], [0.5707362, 0.2708223, 0.0889501, 0.0694914]],
    ),
    "loupe": (
        [[0.7216564, 0.262775, 0.2659265, -0.2655556, 0.2650189, 0.2551539, -0.2650726, -0.2516399],
         [-0.1397156, -0.3758974, -0.3804124, 0.37988, -0.3790953, -0.3650014, 0.3789984, 0.3599711]],
        [[0.0348258, 0.2483428, 0.4386695, 0.2781618], [0.5592679, 0.1126541, 0.1706269, 0.1574511]],
    ),
}


@pytest.mark.parametrize("variant", ["netvlad", "loupe"])
def test_netvlad_seeded_regression(variant: str) -> None:
    torch.manual_seed(0)
    m = NetVLAD(dim=16, clusters=4, out_dim=8, variant=variant)  # train mode: Loupe's BN uses batch statistics
    g = torch.Generator().manual_seed(1)
    tokens = torch.randn(2, 10, 16, generator=g)
    weights = torch.rand(2, 10, generator=g) * 2
    descriptor, assignment = m(tokens, weights)
    expected_descriptor, expected_assignment = NETVLAD[variant]
    torch.testing.assert_close(descriptor.detach(), torch.tensor(expected_descriptor), atol=ATOL, rtol=0)
    torch.testing.assert_close(assignment[0, :2].detach(), torch.tensor(expected_assignment), atol=ATOL, rtol=0)


TINY_IMAGE = [[-0.0550889, 0.1957029, -0.2213371, 0.0799911, -0.0976012, 0.0029487, -0.0214793, 0.1417108],
              [-0.1147586, 0.1384792, -0.0452951, -0.1001109, -0.0607225, 0.0132503, -0.0604656, -0.0145672]]
TINY_POINT = [[-0.0626091, -0.1077563, -0.0457618, -0.1062433, 0.1039343, 0.1725897, -0.0723668, -0.0879096],
              [-0.0152448, -0.0499545, -0.0504081, -0.1791389, 0.0794902, 0.1161862, -0.0244765, -0.016505]]


# The tiny preset's model sizes when these values were computed, written out so that retuning the
# preset later does not change what this test pins.
TINY_SIZES = dict(
    image_size=(64, 128), patch_size=8, image_dim=64, image_depth=2, image_heads=2, image_trainable_blocks=2,
    point_tokens=64, group_size=16, pointnet_widths=(32, 64, 128, 256), point_dim=64, point_depth=2, point_heads=2,
    clusters=8, descriptor_dim=64,
)


def test_tiny_model_descriptors_seeded_regression() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(**TINY_SIZES)
    model = build_model(cfg).eval()
    g = torch.Generator().manual_seed(2)
    image = torch.randn(2, 3, *cfg.image_size, generator=g)
    neigh = torch.randn(2, cfg.point_tokens, cfg.group_size, 3, generator=g) * 0.5
    centers = torch.randn(2, cfg.point_tokens, 3, generator=g) * 10
    with torch.no_grad():
        img, pc = model(image, neigh, centers)
    torch.testing.assert_close(img.descriptor[:, :8], torch.tensor(TINY_IMAGE), atol=ATOL, rtol=0)
    torch.testing.assert_close(pc.descriptor[:, :8], torch.tensor(TINY_POINT), atol=ATOL, rtol=0)
