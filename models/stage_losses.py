"""The losses of the KITTI baselines' training stages (METHOD.md section 9), as pure functions.

- `batch_hard_triplet`: the teachers' stage. For each anchor the farthest positive and the nearest
  negative of the batch (Euclidean, unnormalised descriptors); with `swap` the negative's distance
  is the smaller of anchor-negative and positive-negative (Balntas et al.); hinge at `margin`;
  averaged over the triplets with a non-zero loss (pytorch-metric-learning's default reducer),
  and that fraction is returned too (Cattaneo's batch growth reads it).
- `distill_smooth_l1`: a student regressing the frozen teacher's output (SmoothL1, beta 1, mean).
- `voxel_pixel_alignment`: VXP's stage 1. Each in-image voxel's feature against the teacher token
  at its cell, SmoothL1 averaged over the channels, weighted by the voxel's inverse depth, mean
  over the in-image voxels (0, not NaN, when a batch has none).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def pose_masks(positions: Tensor, *, positive_radius: float, negative_radius: float) -> tuple[Tensor, Tensor]:
    """(B, 2) planar positions -> (positive, negative) (B, B) masks: within / beyond the radii, self excluded."""
    d = torch.cdist(positions.double(), positions.double())
    eye = torch.eye(len(positions), dtype=torch.bool, device=positions.device)
    return (d <= positive_radius) & ~eye, d > negative_radius


def batch_hard_triplet(descriptors: Tensor, *, positives: Tensor, negatives: Tensor, margin: float = 0.3,
                       swap: bool = True) -> tuple[Tensor, Tensor]:
    """(loss, fraction of anchors whose hardest triplet is non-zero) over the anchors with both."""
    d = torch.cdist(descriptors, descriptors)
    valid = positives.any(1) & negatives.any(1)
    if not bool(valid.any()):
        zero = descriptors.sum() * 0.0
        return zero, zero.detach()
    far = torch.where(positives, d, torch.full_like(d, -torch.inf))
    d_ap, p_idx = far.max(dim=1)
    near = torch.where(negatives, d, torch.full_like(d, torch.inf))
    d_an, n_idx = near.min(dim=1)
    if swap:
        d_pn = d[p_idx.clamp_min(0), n_idx.clamp_min(0)]
        d_an = torch.minimum(d_an, d_pn)
    hinge = F.relu(d_ap - d_an + margin)[valid]
    nonzero = hinge > 0
    loss = hinge[nonzero].mean() if bool(nonzero.any()) else hinge.sum() * 0.0
    return loss, nonzero.float().mean().detach()


def distill_smooth_l1(student: Tensor, teacher: Tensor, *, beta: float = 1.0) -> Tensor:
    """SmoothL1 of the student against the teacher's (detached) output, mean over every element."""
    return F.smooth_l1_loss(student, teacher.detach(), beta=beta)


def voxel_pixel_alignment(*, voxel_features: Tensor, cells: Tensor, depth: Tensor, in_image: Tensor,
                          teacher_tokens: Tensor, grid: tuple[int, int], beta: float = 1.0) -> Tensor:
    """(B, N, C) voxel features, (B, N, 2) token cells (row, col), (B, N) depth and in-image mask,
    (B, h*w, C) teacher tokens -> the inverse-depth weighted SmoothL1 of VXP's local stage."""
    h, w = grid
    b, n, c = voxel_features.shape
    flat = (cells[..., 0] * w + cells[..., 1]).clamp(0, h * w - 1)  # (B, N)
    target = torch.gather(teacher_tokens.detach(), 1, flat.unsqueeze(-1).expand(b, n, c))
    per_voxel = F.smooth_l1_loss(voxel_features, target, beta=beta, reduction="none").mean(-1)  # (B, N)
    weight = torch.where(in_image, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth))
    count = in_image.sum()
    if int(count) == 0:
        return voxel_features.sum() * 0.0
    return (per_voxel * weight).sum() / count
