from __future__ import annotations

import pytest
import torch

from models.netvlad import NetVLAD

VARIANTS = ("netvlad", "loupe")


def _make(variant: str, *, dim: int = 16, clusters: int = 4, out_dim: int = 8) -> NetVLAD:
    torch.manual_seed(0)
    return NetVLAD(dim=dim, clusters=clusters, out_dim=out_dim, variant=variant)


def _tokens(b: int = 3, n: int = 10, d: int = 16) -> torch.Tensor:
    return torch.randn(b, n, d, generator=torch.Generator().manual_seed(1))


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("train", [True, False])
def test_uniform_saliency_equals_plain_netvlad_exactly(variant: str, train: bool) -> None:
    m = _make(variant).train(train)
    x = _tokens()
    plain, a_plain = m(x)
    weighted, a_weighted = m(x, torch.ones(3, 10))
    assert torch.equal(plain, weighted)
    assert torch.equal(a_plain, a_weighted)


@pytest.mark.parametrize("variant", VARIANTS)
def test_descriptor_unit_norm_and_assignment_sums_to_one(variant: str) -> None:
    m = _make(variant)
    desc, assignment = m(_tokens())
    assert desc.shape == (3, 8)
    assert assignment.shape == (3, 10, 4)
    torch.testing.assert_close(desc.norm(dim=-1), torch.ones(3))
    torch.testing.assert_close(assignment.sum(dim=-1), torch.ones(3, 10))
    assert (assignment >= 0).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_weights_change_the_descriptor(variant: str) -> None:
    m = _make(variant).eval()
    x = _tokens()
    w = torch.rand(3, 10, generator=torch.Generator().manual_seed(2)) * 2
    plain, _ = m(x)
    weighted, _ = m(x, w)
    assert (plain - weighted).abs().max() > 1e-3


@pytest.mark.parametrize("variant", VARIANTS)
def test_zero_weight_token_is_ignored(variant: str) -> None:
    # A token with weight 0 contributes nothing to V, so changing it must not move the descriptor.
    m = _make(variant).eval()
    x = _tokens()
    w = torch.ones(3, 10)
    w[:, 0] = 0
    y = x.clone()
    y[:, 0] += 5.0
    torch.testing.assert_close(m(x, w)[0], m(y, w)[0])


def test_loupe_parameter_count_matches_paper() -> None:
    # Paper Tab. 6: 6.41 M per aggregator at D = 384, K = 64, D_g = 256.
    m = NetVLAD(dim=384, clusters=64, out_dim=256, variant="loupe")
    n = sum(p.numel() for p in m.parameters() if p.requires_grad)
    assert abs(n - 6.41e6) / 6.41e6 < 0.01, n


@pytest.mark.parametrize("variant", VARIANTS)
def test_gradients_reach_tokens_weights_and_parameters(variant: str) -> None:
    m = _make(variant)
    x = _tokens().requires_grad_()
    w = torch.rand(3, 10).requires_grad_()
    desc, _ = m(x, w)
    (desc * torch.randn_like(desc)).sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert torch.isfinite(w.grad).all() and w.grad.abs().sum() > 0
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_rejects_bad_shapes_and_variant() -> None:
    m = _make("netvlad")
    with pytest.raises(ValueError, match="tokens"):
        m(torch.randn(3, 10, 5))
    with pytest.raises(ValueError, match="weights"):
        m(_tokens(), torch.ones(3, 9))
    with pytest.raises(ValueError, match="variant"):
        NetVLAD(dim=4, clusters=2, out_dim=2, variant="vlad")  # type: ignore[arg-type]
