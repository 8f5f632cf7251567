"""The KITTI baselines' stage losses on hand-computed values (models/stage_losses.py)."""

from __future__ import annotations

import pytest
import torch

from models.stage_losses import batch_hard_triplet, distill_smooth_l1, pose_masks, voxel_pixel_alignment


def _three() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    desc = torch.tensor([[0.0], [1.0], [1.5]])  # anchor, its positive, a negative of both
    positions = torch.tensor([[0.0, 0.0], [5.0, 0.0], [100.0, 0.0]])
    pos, neg = pose_masks(positions, positive_radius=10.0, negative_radius=25.0)
    return desc, pos, neg


def test_pose_masks_use_the_radii_and_exclude_self() -> None:
    _, pos, neg = _three()
    assert pos.tolist() == [[False, True, False], [True, False, False], [False, False, False]]
    assert neg.tolist() == [[False, False, True], [False, False, True], [True, True, False]]


def test_batch_hard_triplet_with_swap_by_hand() -> None:
    desc, pos, neg = _three()
    # anchor 0: d_ap 1, d_an min(1.5, d(p, n) = 0.5) -> 1 - 0.5 + 0.3; anchor 1: d_ap 1, d_an 0.5 -> 0.8;
    # frame 2 has no positive: not an anchor
    loss, frac = batch_hard_triplet(desc, positives=pos, negatives=neg, margin=0.3, swap=True)
    assert loss.item() == pytest.approx(0.8) and frac.item() == pytest.approx(1.0)


def test_batch_hard_triplet_without_swap_averages_the_non_zero_triplets() -> None:
    desc, pos, neg = _three()
    # anchor 0: 1 - 1.5 + 0.3 < 0 (zero, left out of the mean); anchor 1: 1 - 0.5 + 0.3 = 0.8
    loss, frac = batch_hard_triplet(desc, positives=pos, negatives=neg, margin=0.3, swap=False)
    assert loss.item() == pytest.approx(0.8) and frac.item() == pytest.approx(0.5)
    desc = desc.clone().requires_grad_(True)
    loss, _ = batch_hard_triplet(desc, positives=pos, negatives=torch.zeros_like(neg), margin=0.3)
    assert loss.item() == 0.0 and loss.requires_grad  # no negative anywhere: zero, not NaN


def test_distill_smooth_l1_by_hand_and_teacher_gets_no_gradient() -> None:
    student = torch.tensor([0.0, 2.0], requires_grad=True)
    teacher = torch.tensor([0.5, 0.0], requires_grad=True)
    loss = distill_smooth_l1(student, teacher)
    assert loss.item() == pytest.approx((0.5 * 0.25 + (2.0 - 0.5)) / 2)
    loss.backward()
    assert teacher.grad is None and student.grad is not None


def test_voxel_pixel_alignment_by_hand() -> None:
    tokens = torch.tensor([[[0.0], [1.0], [2.0], [3.0]]])  # a 2 x 2 grid, row-major
    feats = torch.tensor([[[0.5], [3.0], [10.0]]])
    cells = torch.tensor([[[0, 1], [1, 1], [0, 0]]])
    depth = torch.tensor([[2.0, 4.0, 1.0]])
    in_image = torch.tensor([[True, True, False]])
    loss = voxel_pixel_alignment(voxel_features=feats, cells=cells, depth=depth, in_image=in_image,
                                 teacher_tokens=tokens, grid=(2, 2))
    # voxel 0: smoothl1(0.5 vs token 1) = 0.125, weight 1/2; voxel 1: 0 (token 3); voxel 2 outside
    assert loss.item() == pytest.approx((0.125 / 2 + 0.0) / 2)
    none = voxel_pixel_alignment(voxel_features=feats, cells=cells, depth=depth, in_image=torch.zeros_like(in_image),
                                 teacher_tokens=tokens, grid=(2, 2))
    assert none.item() == 0.0  # no voxel in view: 0 (the published code gives NaN)
