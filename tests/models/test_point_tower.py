from __future__ import annotations

import numpy as np
import pytest
import torch

from models.point_tower import MiniPointNet, PointTower, farthest_point_sample, group_points, knn_indices


def _cloud(b: int = 2, n: int = 300, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, 3, generator=g) * torch.tensor([20.0, 20.0, 2.0])


def test_fps_is_distinct_deterministic_and_starts_at_zero() -> None:
    pts = _cloud()
    idx = farthest_point_sample(pts, num_samples=50)
    assert idx.shape == (2, 50)
    assert torch.equal(idx, farthest_point_sample(pts.clone(), num_samples=50))
    assert torch.all(idx[:, 0] == 0)
    for row in idx:
        assert len(set(row.tolist())) == 50
    # The second centre is the point farthest from the first.
    d0 = ((pts - pts[:, :1]) ** 2).sum(-1)
    assert torch.equal(idx[:, 1], d0.argmax(dim=1))


def test_fps_greedy_property_against_numpy() -> None:
    pts = _cloud(b=1, n=120, seed=3)[0].double().numpy()
    chosen = [0]
    nearest = np.full(len(pts), np.inf)
    for _ in range(19):
        nearest = np.minimum(nearest, ((pts - pts[chosen[-1]]) ** 2).sum(1))
        chosen.append(int(nearest.argmax()))
    got = farthest_point_sample(torch.from_numpy(pts)[None], num_samples=20)[0].tolist()
    assert got == chosen


def test_knn_matches_brute_force_and_contains_the_centre() -> None:
    pts = _cloud(b=2, n=200, seed=1)
    centres = farthest_point_sample(pts, num_samples=16)
    nn_idx = knn_indices(pts, centres, k=8, chunk=5)  # small chunks: exercise the chunk seams
    for b in range(2):
        for g in range(16):
            c = int(centres[b, g])
            d = ((pts[b] - pts[b, c]) ** 2).sum(-1).numpy()
            expected = set(np.argsort(d, kind="stable")[:8].tolist())
            assert set(nn_idx[b, g].tolist()) == expected
            assert int(nn_idx[b, g, 0]) == c


def test_centre_stays_in_its_group_with_duplicate_points() -> None:
    pts = _cloud(b=1, n=40, seed=2)
    pts = torch.cat([pts, pts], dim=1)  # every point twice: ties at distance 0
    centres = farthest_point_sample(pts, num_samples=10)
    nn_idx = knn_indices(pts, centres, k=4)
    assert torch.equal(nn_idx[..., 0], centres)


def test_group_points_shapes_centering_and_batching() -> None:
    pts = _cloud(b=3, n=256, seed=4)
    neigh, centers = group_points(pts, num_groups=32, group_size=16)
    assert neigh.shape == (3, 32, 16, 3) and centers.shape == (3, 32, 3)
    # Centred on the centre, which is the first (distance-0) member of its own group.
    assert torch.allclose(neigh[:, :, 0], torch.zeros(3, 32, 3))
    # Every centre is a point of its own cloud, every neighbour is too.
    exact = "donot_use_mm_for_euclid_dist"
    assert torch.cdist(centers, pts, compute_mode=exact).min(dim=2).values.max() < 1e-5
    members = (neigh + centers.unsqueeze(2)).reshape(3, -1, 3)
    assert torch.cdist(members, pts, compute_mode=exact).min(dim=2).values.max() < 1e-4
    # Batched grouping is the per-sample grouping.
    n1, c1 = group_points(pts[1:2], num_groups=32, group_size=16)
    assert torch.allclose(n1, neigh[1:2]) and torch.allclose(c1, centers[1:2])


@pytest.mark.parametrize(("groups", "k"), [(300, 4), (8, 300), (0, 4)])
def test_group_points_rejects_impossible_sizes(groups: int, k: int) -> None:
    with pytest.raises(ValueError, match="must be in"):
        group_points(_cloud(b=1, n=200), num_groups=groups, group_size=k)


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
        widths=(8, 16, 32, 64), tokenizer_l2=False, dim=32, depth=2, heads=2, mlp_ratio=2.0, cls_token=cls_token
    )
    neigh, centers = group_points(_cloud(b=2, n=128), num_groups=16, group_size=8)
    feats = tower(neigh, centers, scores="attention")
    assert feats.tokens.shape == (2, 16 + cls_token, 32)
    assert feats.has_cls is cls_token and feats.grid is None
    # Scores are attention probabilities: the CLS row or the column mean both sum to 1 per head.
    assert feats.scores.shape == (2, 2, 16 + cls_token)
    assert torch.allclose(feats.scores.sum(-1), torch.ones(2, 2), atol=1e-5)
    with pytest.raises(ValueError, match="expected neighborhoods"):
        tower(neigh, centers[:, :-1])
