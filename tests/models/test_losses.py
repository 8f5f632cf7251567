from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from models import losses as L
from models.config import BASELINE_LOSS_FIELDS, LossConfig

ATOL = 1e-4  # parity tolerance of shared/data/parity/README.md

# The released code's loss configuration: joint InfoNCE, distance relation, smooth-L1.
CODE = dict(infonce="joint", euc_relation="distance", relation_loss="smooth_l1")


@pytest.fixture
def ref(parity_data) -> dict[str, np.ndarray]:
    data = np.load(parity_data)
    return {k: data[k] for k in data.files}


@pytest.fixture
def pair() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    img = F.normalize(torch.randn(6, 32, generator=g, dtype=torch.float64), dim=-1)
    pc = F.normalize(img + 0.7 * torch.randn(6, 32, generator=g, dtype=torch.float64), dim=-1)
    return img, pc


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a)


# ----------------------------------------------------------------------------- parity


@pytest.mark.parametrize("form", ["one_way", "symmetric", "joint"])
def test_infonce_parity(ref, form: str) -> None:
    loss = L.build_loss(LossConfig(infonce=form, temperature=0.07))
    out = loss(_t(ref["img"]), _t(ref["pc"]))
    assert abs(out["infonce"].item() - float(ref[f"infonce_{form}_tau007"])) < ATOL


def test_relation_term_parity_through_module(ref) -> None:
    # Distance and angle terms of the released code, reported unweighted by the module.
    out = L.build_loss(LossConfig(**CODE))(_t(ref["img"]), _t(ref["pc"]))
    assert abs(out["euc"].item() - float(ref["rel_distance_smoothl1"])) < ATOL
    assert abs(out["angle"].item() - float(ref["rel_angle_smoothl1"])) < ATOL


def test_euclidean_distance_relation_matrix_parity(ref) -> None:
    rel = L.euclidean_relation(_t(ref["img"]), kind="distance")
    np.testing.assert_allclose(rel.numpy(), ref["euc_dist_img_mean_normalised"], atol=ATOL, rtol=0)


def test_hyperbolic_matrices_parity(ref) -> None:
    from models import hyperbolic as H

    p_img, p_pc = H.expmap0(_t(ref["img"]), c=0.1), H.expmap0(_t(ref["pc"]), c=0.1)
    np.testing.assert_allclose(p_img.numpy(), ref["poincare_img"], atol=ATOL, rtol=0)
    np.testing.assert_allclose(H.pairwise_dist(p_img, c=0.1, denom_offset=1e-5).numpy(),
                               ref["hyp_dist_img"], atol=ATOL, rtol=0)
    np.testing.assert_allclose(H.pairwise_dist(p_img, p_pc, c=0.1, denom_offset=1e-5).numpy(),
                               ref["hyp_dist_img_pc"], atol=ATOL, rtol=0)


def test_hyperbolic_relation_parity(ref) -> None:
    """`rel_hyperbolic_smoothl1` carries a rounding artefact of the released code.

    The released code divides by the mean of the entries ``> 0``; two diagonal entries of its
    image matrix came out as ~3.5e-16 instead of 0, so it averaged 56 distances over 58 entries.
    That shifts the loss by ~6e-4 (more than the 1e-4 tolerance). We normalise by the
    off-diagonal mean, the quantity the mask was meant to compute, and check both facts:
    (1) our image relation is the reference matrix normalised by its off-diagonal mean;
    (2) with the reference's own count of positives, our point relation reproduces the value.
    """
    ref_img = _t(ref["hyp_dist_img"])
    ours_img = L.hyperbolic_relation(_t(ref["img"]), c=0.1)
    ours_pc = L.hyperbolic_relation(_t(ref["pc"]), c=0.1)
    off = ~torch.eye(8, dtype=torch.bool)
    np.testing.assert_allclose(ours_img.numpy(), (ref_img / ref_img[off].mean()).numpy(), atol=1e-8, rtol=0)

    assert int((ref_img.diagonal() > 0).sum()) == 2, "reference diagonal changed: compare the value directly"
    released_img = ref_img / ref_img[ref_img > 0].mean()
    value = F.smooth_l1_loss(released_img, ours_pc).item()
    assert abs(value - float(ref["rel_hyperbolic_smoothl1"])) < ATOL
    # And our own term differs from it only through that normaliser.
    ours = L.build_loss(LossConfig(**CODE, hyp_curvature=0.1))(_t(ref["img"]), _t(ref["pc"]))["hyp"].item()
    assert abs(ours - F.smooth_l1_loss(ours_img, ours_pc).item()) < 1e-12


# ----------------------------------------------------------------------------- switches


def _total(pair, **kw) -> float:
    return L.build_loss(LossConfig(**kw))(*pair)["total"].item()


def test_infonce_forms_differ(pair) -> None:
    values = {f: _total(pair, infonce=f) for f in ("one_way", "symmetric", "joint")}
    assert len({round(v, 10) for v in values.values()}) == 3, values


def test_temperature_changes_loss(pair) -> None:
    assert abs(_total(pair, temperature=0.07) - _total(pair, temperature=0.5)) > 1e-4


def test_learnable_temperature_is_a_trained_parameter(pair) -> None:
    fixed = L.build_loss(LossConfig())
    learn = L.build_loss(LossConfig(learnable_temperature=True))
    assert list(fixed.parameters()) == []
    params = list(learn.parameters())
    assert len(params) == 1
    # Same starting value (up to the float32 parameter's rounding of log tau); the difference
    # is that tau moves under training.
    before = learn(*pair)["total"]
    fixed_before = fixed(*pair)["total"].item()
    assert abs(before.item() - fixed_before) < 1e-6
    before.backward()
    assert params[0].grad is not None and params[0].grad.abs() > 0
    with torch.no_grad():
        params[0] -= 0.5 * params[0].grad
    assert abs(learn(*pair)["total"].item() - before.item()) > 1e-4
    assert fixed(*pair)["total"].item() == fixed_before
    assert learn.temperature.item() > 0


def test_learnable_temperature_floor() -> None:
    loss = L.build_loss(LossConfig(learnable_temperature=True))
    with torch.no_grad():
        loss.log_temperature.fill_(-20.0)
    assert loss.temperature.item() == pytest.approx(L.MIN_LEARNED_TEMPERATURE)


def test_euc_relation_changes_loss(pair) -> None:
    a = L.build_loss(LossConfig(euc_relation="dot"))(*pair)
    b = L.build_loss(LossConfig(euc_relation="distance"))(*pair)
    assert abs(a["euc"].item() - b["euc"].item()) > 1e-6
    assert abs(a["total"].item() - b["total"].item()) > 1e-6


def test_relation_loss_changes_loss(pair) -> None:
    a = L.build_loss(LossConfig(relation_loss="mse", angle_weight=1.0))(*pair)
    b = L.build_loss(LossConfig(relation_loss="smooth_l1", angle_weight=1.0))(*pair)
    for term in ("euc", "hyp", "angle", "total"):
        assert abs(a[term].item() - b[term].item()) > 1e-8, term


def test_curvature_changes_hyperbolic_term(pair) -> None:
    a = L.build_loss(LossConfig(hyp_curvature=0.1))(*pair)
    b = L.build_loss(LossConfig(hyp_curvature=1.0))(*pair)
    assert abs(a["hyp"].item() - b["hyp"].item()) > 1e-6
    assert abs(a["total"].item() - b["total"].item()) > 1e-6


@pytest.mark.parametrize("term,key", [("euc", "euc_weight"), ("hyp", "hyp_weight"), ("angle", "angle_weight")])
def test_each_weight_scales_its_term(pair, term: str, key: str) -> None:
    zero = {"euc_weight": 0.0, "hyp_weight": 0.0, "angle_weight": 0.0}
    off = L.build_loss(LossConfig(**zero))(*pair)
    on = L.build_loss(LossConfig(**{**zero, key: 3.0}))(*pair)
    assert on[term].item() > 0
    # A zero-weight term is still reported (unweighted), but not added and carries no graph.
    assert off[term].item() == pytest.approx(on[term].item(), abs=1e-12)
    assert off["total"].item() == pytest.approx(off["infonce"].item(), abs=1e-12)
    assert on["total"].item() == pytest.approx(on["infonce"].item() + 3.0 * on[term].item(), abs=1e-12)


def test_zero_weight_terms_carry_no_gradient(pair) -> None:
    img, pc = (t.clone().requires_grad_() for t in pair)
    out = L.build_loss(LossConfig(angle_weight=0.0))(img, pc)
    assert not out["angle"].requires_grad
    assert out["euc"].requires_grad and out["hyp"].requires_grad
    assert set(out) == {"total", "infonce", "euc", "hyp", "angle"}


def test_every_loss_config_key_is_covered() -> None:
    # Guard against a key added to LossConfig without a switch test here.
    covered = {"infonce", "temperature", "learnable_temperature", "euc_weight", "hyp_weight",
               "angle_weight", "euc_relation", "hyp_curvature", "relation_loss"}
    # The loss switch and the baselines' fields: tests/models/test_baselines.py.
    covered |= set(BASELINE_LOSS_FIELDS)
    assert set(LossConfig.model_fields) == covered


# ----------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("form", ["one_way", "symmetric", "joint"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_finite_with_duplicate_samples(pair, form: str, dtype: torch.dtype) -> None:
    img, pc = (t.to(dtype) for t in pair)
    # Two identical samples: zero distances off the diagonal, zero difference vectors.
    img = torch.cat([img, img[:1]]).requires_grad_()
    pc = torch.cat([pc, pc[:1]]).requires_grad_()
    cfg = LossConfig(infonce=form, learnable_temperature=True, euc_relation="distance",
                     angle_weight=1.0, relation_loss="smooth_l1")
    loss = L.build_loss(cfg)
    out = loss(img, pc)
    assert all(torch.isfinite(v) for v in out.values())
    out["total"].backward()
    assert torch.isfinite(img.grad).all() and torch.isfinite(pc.grad).all()
    assert img.grad.abs().sum() > 0 and pc.grad.abs().sum() > 0
    assert torch.isfinite(loss.log_temperature.grad)


def test_angle_relation_zero_when_index_repeats(pair) -> None:
    psi = L.angle_relation(pair[0])
    b = psi.shape[0]
    idx = torch.arange(b)
    assert torch.equal(psi[idx, idx, :], torch.zeros(b, b, dtype=psi.dtype))
    assert torch.equal(psi[idx, :, idx], torch.zeros(b, b, dtype=psi.dtype))
    # Off those, psi[i, j, j] = |e_ij|^2 = 1.
    j = (idx + 1) % b
    torch.testing.assert_close(psi[idx, j, j], torch.ones(b, dtype=psi.dtype))


def test_rejects_mismatched_inputs(pair) -> None:
    loss = L.build_loss(LossConfig())
    with pytest.raises(ValueError, match="img and pc"):
        loss(pair[0], pair[1][:, :5])


@pytest.mark.parametrize("form", ["one_way", "symmetric", "joint"])
def test_batch_of_one_gives_zero_not_nan(pair, form: str) -> None:
    # No negatives and no pairs: every term is exactly 0 (a trailing batch of one must not crash).
    cfg = LossConfig(infonce=form, euc_relation="distance", angle_weight=1.0)
    out = L.build_loss(cfg)(pair[0][:1], pair[1][:1])
    for name, value in out.items():
        assert value.item() == 0.0, name
