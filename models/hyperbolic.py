"""Poincare-ball maths (curvature -c, radius 1/sqrt(c)) as pure functions (METHOD.md section 4).

Every function takes the curvature as the keyword ``c`` (> 0) and works on the last dimension,
broadcasting over the others. Clamps are explicit and say what they guard against.
The released code's numerics are reachable through keyword arguments
(``mobius_add(..., denom_offset=1e-5)``); the defaults are the exact formulas.
"""

from __future__ import annotations

import torch
from torch import Tensor

# Smallest norm used as a divisor: keeps v / |v| finite at v = 0 (where every limit used here
# is finite) without changing any representable non-zero norm in float32 or float64.
MIN_NORM = 1e-15
# The released code clamps the artanh argument to [-1 + 1e-5, 1 - 1e-5]; near 1 artanh
# diverges, and points that rounding pushed onto the boundary would give inf distances.
ARTANH_CLAMP = 1e-5
# The released code keeps points at norm <= (1 - 1e-3) / sqrt(c): tanh saturates to 1 in
# float32 for sqrt(c)|v| > ~9, which would put exp-mapped points exactly on the boundary.
PROJECT_EPS = 1e-3


def _check_c(c: float) -> float:
    if not c > 0:
        raise ValueError(f"curvature c must be > 0, got {c=}")
    return float(c)


def _norm(x: Tensor) -> Tensor:
    """|x| over the last dim (keepdim), with a gradient of 0 rather than NaN at x = 0."""
    sq = (x * x).sum(dim=-1, keepdim=True)
    # sqrt'(0) is infinite; evaluate sqrt on a safe value where sq == 0 and mask the result,
    # so both the value (exactly 0) and the gradient (0) are finite.
    zero = sq == 0
    return torch.where(zero, torch.zeros_like(sq), torch.where(zero, torch.ones_like(sq), sq).sqrt())


def artanh(x: Tensor, *, clamp: float = ARTANH_CLAMP) -> Tensor:
    """artanh with the argument clamped to [-1 + clamp, 1 - clamp] (finite at the boundary)."""
    x = x.clamp(-1 + clamp, 1 - clamp)
    return 0.5 * (torch.log1p(x) - torch.log1p(-x))


def mobius_add(x: Tensor, y: Tensor, *, c: float, denom_offset: float = 0.0) -> Tensor:
    """x (+)_c y = ((1 + 2c<x,y> + c|y|^2) x + (1 - c|x|^2) y) / (1 + 2c<x,y> + c^2|x|^2|y|^2).

    ``denom_offset=1e-5`` reproduces the released code, which adds 1e-5 to the denominator.
    """
    c = _check_c(c)
    xy = (x * y).sum(dim=-1, keepdim=True)
    x2 = (x * x).sum(dim=-1, keepdim=True)
    y2 = (y * y).sum(dim=-1, keepdim=True)
    num = (1 + 2 * c * xy + c * y2) * x + (1 - c * x2) * y
    # Inside the ball the denominator is >= (1 - c|x||y|)^2 > 0; it only reaches 0 for two
    # antipodal points on the boundary, so the clamp never changes an in-ball value.
    denom = (1 + 2 * c * xy + c * c * x2 * y2).clamp_min(MIN_NORM) + denom_offset
    return num / denom


def expmap0(v: Tensor, *, c: float) -> Tensor:
    """exp_0^c(v) = tanh(sqrt(c)|v|) v / (sqrt(c)|v|) (tangent space at 0 -> ball)."""
    sqrt_c = _check_c(c) ** 0.5
    n = _norm(v).clamp_min(MIN_NORM)  # at v = 0 the ratio's limit is v itself (= 0)
    return torch.tanh(sqrt_c * n) * v / (sqrt_c * n)


def project(x: Tensor, *, c: float, eps: float = PROJECT_EPS) -> Tensor:
    """Rescale points so that |x| <= (1 - eps) / sqrt(c); points already inside are unchanged."""
    max_norm = (1 - eps) / _check_c(c) ** 0.5
    n = _norm(x).clamp_min(MIN_NORM)
    return torch.where(n > max_norm, x / n * max_norm, x)


def dist(
    x: Tensor, y: Tensor, *, c: float, denom_offset: float = 0.0, clamp: float = ARTANH_CLAMP
) -> Tensor:
    """d_c(x, y) = 2/sqrt(c) artanh(sqrt(c) |(-x) (+)_c y|), over the last dim (no keepdim)."""
    sqrt_c = _check_c(c) ** 0.5
    diff = mobius_add(-x, y, c=c, denom_offset=denom_offset)
    return (2 / sqrt_c) * artanh(sqrt_c * _norm(diff), clamp=clamp).squeeze(-1)


def pairwise_dist(
    x: Tensor, y: Tensor | None = None, *, c: float, denom_offset: float = 0.0, clamp: float = ARTANH_CLAMP
) -> Tensor:
    """Distance matrix: x (N, D), y (M, D) (default x) -> (N, M) with entry (i, j) = d_c(x_i, y_j)."""
    y = x if y is None else y
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"x and y must be (N, D) and (M, D), got {tuple(x.shape)} and {tuple(y.shape)}")
    # Broadcast to (N, M, D): memory N*M*D, fine for in-batch relations (N, M = batch size).
    return dist(x.unsqueeze(1), y.unsqueeze(0), c=c, denom_offset=denom_offset, clamp=clamp)
