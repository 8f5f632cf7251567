"""Training losses of SaliencyI2PLoc (METHOD.md section 4): InfoNCE + relation consistency.

Relation terms compare a (B, B) (or (B, B, B) for angles) relation computed within the image
batch with the same relation within the point batch. The pure functions below compute the
relations; :class:`I2PLoss` combines them from flat keyword arguments and `build_loss` maps a
:class:`LossConfig` onto those.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models import hyperbolic
from models.config import BASELINE_LOSS_FIELDS, LossConfig

# A learnable temperature is clamped from below, as CLIP clamps its logit scale at 100:
# an unbounded 1/tau lets the logits blow up and training diverge.
MIN_LEARNED_TEMPERATURE = 0.01


# ----------------------------------------------------------------------------- InfoNCE


def infonce(*, img: Tensor, pc: Tensor, temperature: Tensor | float,
            form: Literal["one_way", "symmetric", "joint"]) -> Tensor:
    """In-batch InfoNCE; pair i (img_i, pc_i) is the positive of anchor i.

    one_way [paper]: image i is the query, all point clouds are keys.
    symmetric: mean of image->points and points->image (CLIP).
    joint [code]: one softmax per anchor over 2B-1 logits: point cloud i against all images,
    plus image i against all other point clouds.
    """
    b = img.shape[0]
    target = torch.arange(b, device=img.device)
    sim = img @ pc.T / temperature  # (B, B): sim[i, j] = img_i . pc_j / tau
    if form == "one_way":
        return F.cross_entropy(sim, target)
    if form == "symmetric":
        return 0.5 * (F.cross_entropy(sim, target) + F.cross_entropy(sim.T, target))
    if form == "joint":
        pc_vs_img = sim.T  # (B, B): row i = pc_i . img_j, the positive on the diagonal
        off_diag = ~torch.eye(b, dtype=torch.bool, device=img.device)
        img_vs_other_pc = sim[off_diag].reshape(b, b - 1)  # row i = img_i . pc_k, k != i
        return F.cross_entropy(torch.cat([pc_vs_img, img_vs_other_pc], dim=1), target)
    raise ValueError(f"infonce form must be one_way, symmetric or joint, got {form=}")


# ----------------------------------------------------------------------------- relations


def mean_offdiagonal(m: Tensor) -> Tensor:
    """Mean of the off-diagonal entries of a (B, B) distance matrix.

    The released code takes the mean of the entries ``> 0``. For its Euclidean distances
    (off-diagonal clamped to >= 1e-6, diagonal set to 0) that is exactly the off-diagonal
    mean; for its Poincare distances the diagonal is only ~0 and float64 rounding leaves some
    diagonal entries at ~1e-16 > 0, so the count (and the loss) depends on rounding noise. We
    use the mean the mask was meant to compute.
    """
    b = m.shape[0]
    if b < 2:
        # No pairs: the (1, 1) matrix is the zero self-distance; dividing by 1 keeps it 0,
        # so a batch of one contributes no relation loss instead of NaN.
        return torch.ones((), dtype=m.dtype, device=m.device)
    off = ~torch.eye(b, dtype=torch.bool, device=m.device)
    # clamp_min: a batch of identical rows has mean 0; dividing the zero matrix by a tiny
    # number keeps it zero instead of producing NaN.
    return m[off].mean().clamp_min(1e-12)


def euclidean_distance_matrix(x: Tensor) -> Tensor:
    """(B, D) -> (B, B) pairwise Euclidean distances, exactly 0 on the diagonal."""
    diff = x.unsqueeze(1) - x.unsqueeze(0)  # (B, B, D)
    sq = (diff * diff).sum(dim=-1)
    # sqrt'(0) is infinite: take the root of a safe value where sq == 0 and mask it, so the
    # diagonal stays exactly 0 with a zero gradient.
    zero = sq == 0
    return torch.where(zero, torch.zeros_like(sq), torch.where(zero, torch.ones_like(sq), sq).sqrt())


def euclidean_relation(x: Tensor, *, kind: Literal["dot", "distance"]) -> Tensor:
    """dot [paper]: Gram matrix x x^T. distance [code]: distance matrix / its mean off-diagonal entry."""
    if kind == "dot":
        return x @ x.T
    if kind == "distance":
        d = euclidean_distance_matrix(x)
        return d / mean_offdiagonal(d)
    raise ValueError(f"euclidean relation must be dot or distance, got {kind=}")


def hyperbolic_relation(x: Tensor, *, c: float) -> Tensor:
    """Poincare distance matrix of exp_0^c(x), divided by its mean off-diagonal entry [code]."""
    # Projection is a no-op for unit-norm descriptors at moderate c (|exp_0(v)| < 0.97/sqrt(c)
    # at c = 0.1); it only acts where float rounding would put a point on the boundary.
    p = hyperbolic.project(hyperbolic.expmap0(x, c=c), c=c)
    # denom_offset: the released Mobius addition adds 1e-5 to its denominator; kept so that
    # the relation matches the released numbers (parity vectors) to ~1e-9.
    d = hyperbolic.pairwise_dist(p, c=c, denom_offset=1e-5)
    return d / mean_offdiagonal(d)


def angle_relation(x: Tensor) -> Tensor:
    """RKD angles: (B, D) -> (B, B, B) with psi[i, j, k] = e_ij . e_ik, e_ij = normalise(x_j - x_i).

    e_ii is the zero vector, so psi[i, j, k] = 0 whenever j = i or k = i.
    """
    diff = x.unsqueeze(0) - x.unsqueeze(1)  # (B, B, D): diff[i, j] = x_j - x_i
    n = euclidean_distance_matrix(x).unsqueeze(-1)  # (B, B, 1), 0 exactly where j = i
    # Divide by 1 where the norm is 0: the difference is the zero vector there anyway.
    e = diff / torch.where(n > 0, n, torch.ones_like(n))
    return e @ e.transpose(1, 2)  # (B, B, B)


def relation_distance(a: Tensor, b: Tensor, *, loss: Literal["mse", "smooth_l1"]) -> Tensor:
    """l(a, b) averaged over all entries: MSE [paper] or smooth-L1 with beta 1 [code]."""
    if loss == "mse":
        return F.mse_loss(a, b)
    if loss == "smooth_l1":
        return F.smooth_l1_loss(a, b, beta=1.0)
    raise ValueError(f"relation loss must be mse or smooth_l1, got {loss=}")


# ----------------------------------------------------------------------------- module


class I2PLoss(nn.Module):
    """total = InfoNCE + euc_weight * L_euc + hyp_weight * L_hyp + angle_weight * L_angle.

    Every term is returned unweighted; a term whose weight is 0 is computed without gradient
    (for reporting) and not added to the total.
    """

    def __init__(
        self,
        *,
        infonce: Literal["one_way", "symmetric", "joint"],
        temperature: float,
        learnable_temperature: bool,
        euc_weight: float,
        hyp_weight: float,
        angle_weight: float,
        euc_relation: Literal["dot", "distance"],
        hyp_curvature: float,
        relation_loss: Literal["mse", "smooth_l1"],
    ) -> None:
        super().__init__()
        if temperature <= 0 or hyp_curvature <= 0 or min(euc_weight, hyp_weight, angle_weight) < 0:
            raise ValueError(f"temperature and hyp_curvature must be > 0 and weights >= 0, got {temperature=} "
                             f"{hyp_curvature=} {euc_weight=} {hyp_weight=} {angle_weight=}")
        self.infonce_form = infonce
        self.initial_temperature = temperature
        self.euc_weight, self.hyp_weight, self.angle_weight = euc_weight, hyp_weight, angle_weight
        self.euc_relation, self.hyp_curvature, self.relation_loss = euc_relation, hyp_curvature, relation_loss
        if learnable_temperature:
            # Log-parameterised so that tau stays positive under any gradient step.
            self.log_temperature: nn.Parameter | None = nn.Parameter(torch.tensor(math.log(temperature)))
        else:
            self.log_temperature = None

    @property
    def temperature(self) -> Tensor | float:
        if self.log_temperature is None:
            return self.initial_temperature
        # Never clamp below the configured start value, or its gradient would be cut at step 0.
        floor = math.log(min(MIN_LEARNED_TEMPERATURE, self.initial_temperature))
        return self.log_temperature.clamp_min(floor).exp()

    def forward(self, img: Tensor, pc: Tensor) -> dict[str, Tensor]:
        """img, pc (B, D) L2-normalised descriptors -> {"total", "infonce", "euc", "hyp", "angle"}."""
        if img.shape != pc.shape or img.ndim != 2:
            raise ValueError(f"img and pc must both be (B, D), got {tuple(img.shape)} and {tuple(pc.shape)}")
        out = {"infonce": infonce(img=img, pc=pc, temperature=self.temperature, form=self.infonce_form)}
        total = out["infonce"]
        terms = (
            ("euc", self.euc_weight, lambda x: euclidean_relation(x, kind=self.euc_relation)),
            ("hyp", self.hyp_weight, lambda x: hyperbolic_relation(x, c=self.hyp_curvature)),
            ("angle", self.angle_weight, angle_relation),
        )
        for name, weight, relation in terms:
            with torch.set_grad_enabled(torch.is_grad_enabled() and weight > 0):
                value = relation_distance(relation(img), relation(pc), loss=self.relation_loss)
            out[name] = value
            if weight > 0:
                total = total + weight * value
        out["total"] = total
        return out


def build_loss(cfg: LossConfig) -> nn.Module:
    """The loss of `cfg` (the one place a LossConfig becomes arguments), switched by `cfg.kind`."""
    if cfg.kind == "triplet":
        from models.baseline_losses import AETripletLoss

        return AETripletLoss(negatives=cfg.triplet_negatives, margin=cfg.triplet_margin)
    if cfg.kind == "clip_soft":
        from models.baseline_losses import ClipSoftLoss

        return ClipSoftLoss(temperature=cfg.temperature)
    return I2PLoss(**cfg.model_dump(exclude=set(BASELINE_LOSS_FIELDS)))
