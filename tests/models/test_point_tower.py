from __future__ import annotations

import pytest
import torch

from models.point_tower import MiniPointNet, PointTower, _MaxOverPoints, max_over_points
from orchestrator.data.grouping import group_batch

# The aggregation head's arguments (what the tower's forward_head runs), small.
HEAD = dict(score_heads="mean", score_weighting="normalized", aggregate_cls=False, clusters=4, out_dim=16,
            aggregator="loupe")


def _groups(points: torch.Tensor, *, num_groups: int, group_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    neigh, centers = group_batch(points.numpy(), num_groups=num_groups, group_size=group_size)
    return torch.from_numpy(neigh), torch.from_numpy(centers)


def _cloud(b: int = 2, n: int = 300, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, 3, generator=g) * torch.tensor([20.0, 20.0, 2.0])


def test_mini_pointnet_is_permutation_invariant_within_a_group() -> None:
    torch.manual_seed(0)
    net = MiniPointNet(widths=(8, 16, 32, 64), dim=24, l2=False).eval()
    neigh = torch.randn(2, 5, 7, 3)
    perm = torch.randperm(7)
    assert torch.allclose(net(neigh), net(neigh[:, :, perm]), atol=1e-5)
    assert net(neigh).shape == (2, 5, 24)
    l2 = MiniPointNet(widths=(8, 16, 32, 64), dim=24, l2=True).eval()
    assert torch.allclose(l2(neigh).norm(dim=-1), torch.ones(2, 5), atol=1e-5)


@pytest.mark.parametrize("cls_token", [False, True])
def test_point_tower_accepts_precomputed_groups(cls_token: bool) -> None:
    torch.manual_seed(0)
    tower = PointTower(
        widths=(8, 16, 32, 64), tokenizer_l2=False, dim=32, depth=2, heads=2, mlp_ratio=2.0, cls_token=cls_token,
        scores="attention", **HEAD,
    )
    neigh, centers = _groups(_cloud(b=2, n=128), num_groups=16, group_size=8)
    feats = tower.forward_features(neigh, centers)
    assert feats.tokens.shape == (2, 16 + cls_token, 32)
    assert feats.has_cls is cls_token and feats.grid is None
    # Scores are attention probabilities: the CLS row or the column mean both sum to 1 per head.
    assert feats.scores.shape == (2, 2, 16 + cls_token)
    assert torch.allclose(feats.scores.sum(-1), torch.ones(2, 2), atol=1e-5)
    with pytest.raises(ValueError, match="expected neighborhoods"):
        tower(neigh, centers[:, :-1])
    out = tower(neigh, centers)  # forward = forward_head(forward_features(...))
    assert out.descriptor.shape == (2, 16) and out.tokens.shape == (2, 16, 32)


def _reference_conv_forward(net: MiniPointNet, neighborhoods: torch.Tensor) -> torch.Tensor:
    """Frozen copy of the tokenizer's math before it became row GEMMs (Conv1d k=1 over (B*G, C, k), amax)."""
    b, g, k, _ = neighborhoods.shape
    x = neighborhoods.reshape(b * g, k, 3).transpose(1, 2)  # (B*G, 3, k)
    f = net.first(x)  # (B*G, w1, k)
    pooled = f.amax(dim=2, keepdim=True)
    f = net.second(torch.cat([pooled.expand(-1, -1, k), f], dim=1))  # (B*G, w3, k)
    token = f.amax(dim=2)
    if net.l2:
        token = torch.nn.functional.normalize(token, dim=-1)
    token = net.proj(token)
    if net.l2:
        token = torch.nn.functional.normalize(token, dim=-1)
    return token.reshape(b, g, -1)


@pytest.mark.parametrize("l2", [False, True])
def test_row_gemm_tokenizer_equals_the_conv_form_forward_and_backward_float64(l2: bool) -> None:
    torch.manual_seed(0)
    net = MiniPointNet(widths=(16, 32, 48, 64), dim=24, l2=l2).double().train()
    ref = MiniPointNet(widths=(16, 32, 48, 64), dim=24, l2=l2).double().train()
    ref.load_state_dict(net.state_dict())
    neigh = torch.randn(3, 10, 12, 3, dtype=torch.float64)
    x_new, x_ref = neigh.clone().requires_grad_(True), neigh.clone().requires_grad_(True)
    out, expected = net(x_new), _reference_conv_forward(ref, x_ref)
    torch.testing.assert_close(out, expected, atol=1e-6, rtol=0)
    upstream = torch.randn_like(out)
    (out * upstream).sum().backward()
    (expected * upstream).sum().backward()
    torch.testing.assert_close(x_new.grad, x_ref.grad, atol=1e-6, rtol=0)
    for (name, p), q in zip(net.named_parameters(), ref.parameters(), strict=True):
        torch.testing.assert_close(p.grad, q.grad, atol=1e-6, rtol=0, msg=name)
    # Batch-norm statistics are updated the same way (train mode).
    for (name, buf), other in zip(net.named_buffers(), ref.buffers(), strict=True):
        torch.testing.assert_close(buf, other, atol=1e-6, rtol=0, msg=name)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32, torch.float64])
def test_max_over_points_is_bit_identical_to_max_with_ties(dtype: torch.dtype) -> None:
    # Values on a coarse grid: many groups and channels have several points tied at the maximum,
    # where the gradient must go to the first of them (as torch.max's does), and nowhere else.
    g = torch.Generator().manual_seed(0)
    x = (torch.randn(6, 9, 5, generator=g) * 2).round().to(dtype)
    upstream = torch.randn(6, 5, generator=g).to(dtype)
    x_ref, x_new = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    ref = x_ref.max(dim=1).values
    new = _MaxOverPoints.apply(x_new)
    (grad_ref,) = torch.autograd.grad(ref, x_ref, upstream)
    (grad_new,) = torch.autograd.grad(new, x_new, upstream)
    assert int(((x == x.amax(dim=1, keepdim=True)).sum(dim=1) > 1).sum()) > 5  # the ties are there
    bits = {torch.bfloat16: torch.int16, torch.float16: torch.int16, torch.float32: torch.int32,
            torch.float64: torch.int64}[dtype]
    assert torch.equal(new.view(bits), ref.view(bits))
    assert torch.equal(grad_new.view(bits), grad_ref.view(bits))  # +0.0 off the maxima, as max's zeros
    assert torch.count_nonzero(grad_new) <= 6 * 5


def test_max_over_points_takes_its_own_backward_in_half_precision_only() -> None:
    x = torch.randn(2, 4, 3, requires_grad=True)
    assert type(max_over_points(x).grad_fn).__name__ == "MaxBackward0"
    xb = x.detach().bfloat16().requires_grad_(True)
    assert type(max_over_points(xb).grad_fn).__name__ == "_MaxOverPointsBackward"
    with torch.no_grad():
        assert max_over_points(xb).grad_fn is None
