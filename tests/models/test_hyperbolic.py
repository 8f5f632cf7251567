from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from models import hyperbolic as H

DTYPES = (torch.float32, torch.float64)
TOL = {torch.float32: 1e-4, torch.float64: 1e-10}


def _ball_points(n: int, d: int, *, c: float, dtype: torch.dtype, seed: int, max_frac: float = 0.9) -> torch.Tensor:
    """n points strictly inside the ball, norms up to max_frac of the radius 1/sqrt(c)."""
    g = torch.Generator().manual_seed(seed)
    direction = torch.nn.functional.normalize(torch.randn(n, d, generator=g, dtype=torch.float64), dim=-1)
    radius = torch.rand(n, 1, generator=g, dtype=torch.float64) * max_frac / c**0.5
    return (direction * radius).to(dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("c", [0.1, 1.0, 3.0])
def test_left_cancellation(dtype: torch.dtype, c: float) -> None:
    x = _ball_points(16, 8, c=c, dtype=dtype, seed=0)
    y = _ball_points(16, 8, c=c, dtype=dtype, seed=1)
    back = H.mobius_add(-x, H.mobius_add(x, y, c=c), c=c)
    torch.testing.assert_close(back, y, atol=TOL[dtype], rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_mobius_add_identity_and_inverse(dtype: torch.dtype) -> None:
    x = _ball_points(10, 5, c=0.5, dtype=dtype, seed=2)
    torch.testing.assert_close(H.mobius_add(x, torch.zeros_like(x), c=0.5), x)
    torch.testing.assert_close(H.mobius_add(torch.zeros_like(x), x, c=0.5), x)
    assert H.mobius_add(-x, x, c=0.5).abs().max() < TOL[dtype]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("c", [0.1, 1.0])
def test_distance_zero_on_self_and_symmetric(dtype: torch.dtype, c: float) -> None:
    x = _ball_points(12, 6, c=c, dtype=dtype, seed=3)
    d = H.pairwise_dist(x, c=c)
    assert d.dtype == dtype
    assert d.diagonal().abs().max() < TOL[dtype]
    torch.testing.assert_close(d, d.T, atol=TOL[dtype] * 10, rtol=0)
    off = ~torch.eye(12, dtype=torch.bool)
    assert (d[off] > 0).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_distance_from_origin_is_closed_form(dtype: torch.dtype) -> None:
    # d(0, x) = 2/sqrt(c) artanh(sqrt(c)|x|): checks the constant factor, not just identities.
    c = 0.7
    x = _ball_points(9, 4, c=c, dtype=dtype, seed=4)
    expected = 2 / c**0.5 * torch.atanh(c**0.5 * x.norm(dim=-1))
    torch.testing.assert_close(H.dist(torch.zeros_like(x), x, c=c), expected, atol=TOL[dtype], rtol=0)


def test_small_curvature_approaches_twice_euclidean() -> None:
    x = _ball_points(6, 3, c=1.0, dtype=torch.float64, seed=5)
    y = _ball_points(6, 3, c=1.0, dtype=torch.float64, seed=6)
    torch.testing.assert_close(H.dist(x, y, c=1e-8), 2 * (x - y).norm(dim=-1), atol=1e-6, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("scale", [1e-6, 1.0, 30.0, 1e4])
def test_expmap0_stays_inside_ball(dtype: torch.dtype, scale: float) -> None:
    c = 0.1
    v = torch.randn(20, 16, generator=torch.Generator().manual_seed(7), dtype=dtype) * scale
    p = H.project(H.expmap0(v, c=c), c=c)
    assert torch.isfinite(p).all()
    assert (p.norm(dim=-1) <= (1 - H.PROJECT_EPS) / c**0.5 * (1 + 1e-6)).all()
    # Direction is preserved by exp_0 and by the projection.
    cos = torch.nn.functional.cosine_similarity(p, v, dim=-1)
    torch.testing.assert_close(cos, torch.ones_like(cos), atol=1e-5, rtol=0)


def test_expmap0_of_zero_is_zero_with_finite_gradient() -> None:
    v = torch.zeros(3, 4, dtype=torch.float64, requires_grad=True)
    p = H.expmap0(v, c=0.5)
    assert torch.equal(p, torch.zeros_like(p))
    p.sum().backward()
    assert torch.isfinite(v.grad).all()


def test_project_leaves_inside_points_unchanged() -> None:
    x = _ball_points(10, 4, c=2.0, dtype=torch.float64, seed=8, max_frac=0.99)
    assert torch.equal(H.project(x, c=2.0), x)
    far = x * 100
    assert (H.project(far, c=2.0).norm(dim=-1) <= (1 - H.PROJECT_EPS) / 2.0**0.5 + 1e-12).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_gradients_finite_near_boundary_and_on_diagonal(dtype: torch.dtype) -> None:
    c = 0.1
    # exp_0 of huge vectors saturates tanh: the points land at the projection radius.
    v = (torch.randn(6, 8, generator=torch.Generator().manual_seed(9), dtype=dtype) * 50).requires_grad_()
    p = H.project(H.expmap0(v, c=c), c=c)
    d = H.pairwise_dist(p, c=c)  # includes d(x, x) = 0 on the diagonal
    assert torch.isfinite(d).all()
    d.sum().backward()
    assert torch.isfinite(v.grad).all()


def test_artanh_clamp_keeps_boundary_finite() -> None:
    x = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0], dtype=torch.float64)
    y = H.artanh(x)
    assert torch.isfinite(y).all()
    torch.testing.assert_close(y[1:4], torch.atanh(x[1:4]))
    torch.testing.assert_close(y[-1], torch.atanh(torch.tensor(1 - H.ARTANH_CLAMP, dtype=torch.float64)))


def test_denominator_offset_changes_distances() -> None:
    x = _ball_points(5, 4, c=1.0, dtype=torch.float64, seed=10)
    plain = H.pairwise_dist(x, c=1.0)
    released = H.pairwise_dist(x, c=1.0, denom_offset=1e-5)
    assert (plain - released).abs().max() > 1e-7


def test_rejects_non_positive_curvature() -> None:
    with pytest.raises(ValueError, match="curvature"):
        H.expmap0(torch.ones(2, 2), c=0.0)


def test_matches_released_code_parity_vectors(parity_data) -> None:
    ref = np.load(parity_data)
    img, pc = torch.from_numpy(ref["img"]), torch.from_numpy(ref["pc"])
    p_img, p_pc = H.expmap0(img, c=0.1), H.expmap0(pc, c=0.1)
    np.testing.assert_allclose(p_img.numpy(), ref["poincare_img"], atol=1e-8, rtol=0)
    # The released Mobius addition adds 1e-5 to its denominator: with it we agree to ~1e-9.
    np.testing.assert_allclose(H.pairwise_dist(p_img, c=0.1, denom_offset=1e-5).numpy(),
                               ref["hyp_dist_img"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(H.pairwise_dist(p_img, p_pc, c=0.1, denom_offset=1e-5).numpy(),
                               ref["hyp_dist_img_pc"], atol=1e-6, rtol=0)


_coord = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, width=64)
_vec = st.lists(_coord, min_size=4, max_size=4)


@settings(max_examples=60, deadline=None)
@given(x=_vec, y=_vec, z=_vec, c=st.floats(min_value=0.05, max_value=5.0))
def test_property_triangle_inequality_and_cancellation(x, y, z, c) -> None:
    # Scale arbitrary coordinates into the ball (norm <= 0.95 radius) so every draw is valid.
    pts = torch.tensor([x, y, z], dtype=torch.float64) * 0.95 / (2 * c**0.5)
    a, b, e = pts
    dab, dbe, dae = H.dist(a, b, c=c), H.dist(b, e, c=c), H.dist(a, e, c=c)
    assert dae <= dab + dbe + 1e-9
    torch.testing.assert_close(H.mobius_add(-a, H.mobius_add(a, b, c=c), c=c), b, atol=1e-9, rtol=0)
