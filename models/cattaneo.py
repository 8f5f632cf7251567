"""Cattaneo et al. (ICRA 2020) as the VXP code builds it for KITTI (METHOD.md section 9).

Image teacher: VGG16 cut at conv5_3 before its ReLU (stride 16), GeM + Linear 512 -> 256; the
layers keep torchvision's `features.N` names, so a torchvision VGG16 state dict loads strictly
(its classifier dropped and named). LiDAR student: hard voxels -> voxel encoder -> sparse 3-D
net -> the dense grid with x folded into channels (a front view) -> ASPP -> NetVLAD -> Linear
(no bias) -> BN1d. At the paper's sizes: 14,846,017 and 11,196,864 parameters.

The teacher's and the student's descriptors are not L2-normalised (triplet and regression
losses are defined on them; retrieval normalises every family's).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.config import cattaneo_front_view
from models.image_tower import CheckpointError, key_list
from models.saliency import TowerOutput
from models.transformer import TowerFeatures
from models.voxel_net import GeMLinearHead, VoxelEncoder, encode_clouds, strided, subm

log = logging.getLogger(__name__)

VGG16_CONVS = (2, 2, 3, 3, 3)  # convolutions per stage; a max-pool after each of the first four


class VGGTeacher(nn.Module):
    """VGG16 features to conv5_3 (no ReLU after it) -> (B, h*w, C) local features -> GeM + Linear."""

    def __init__(self, *, image_size: tuple[int, int], widths: Sequence[int], out_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for stage, (convs, width) in enumerate(zip(VGG16_CONVS, widths, strict=True)):
            for _ in range(convs):
                layers += [nn.Conv2d(c_in, width, 3, padding=1), nn.ReLU(inplace=True)]
                c_in = width
            if stage < 4:
                layers.append(nn.MaxPool2d(2, 2))
        self.features = nn.Sequential(*layers[:-1])  # cut before conv5_3's ReLU
        for m in self.features:  # torchvision's VGG init: PyTorch's default shrinks 13 stacked convs to ~0
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(m.bias)
        self.image_size = tuple(image_size)
        self.grid_size = (image_size[0] // 16, image_size[1] // 16)
        self.has_cls = False
        self.head = GeMLinearHead(dim=c_in, out_dim=out_dim)

    def forward_features(self, image: Tensor) -> TowerFeatures:
        h, w = self.image_size
        if image.ndim != 4 or tuple(image.shape[1:]) != (3, h, w):
            raise ValueError(f"image must be (B, 3, {h}, {w}), got shape {tuple(image.shape)}")
        x = self.features(image)
        return TowerFeatures(tokens=x.flatten(2).transpose(1, 2), scores=None, has_cls=False, grid=tuple(x.shape[2:]))

    def forward_head(self, feats: TowerFeatures) -> TowerOutput:
        return self.head(feats)

    def forward(self, image: Tensor) -> TowerOutput:
        return self.forward_head(self.forward_features(image))

    def load_pretrained(self, state: Mapping[str, Tensor], *, source: str) -> dict[str, list[str]]:
        """A torchvision VGG16 state dict, strictly: `features.*` up to conv5_3; the classifier and
        nothing else is dropped (named); GeM and the Linear start fresh."""
        own = self.features.state_dict()
        dropped = sorted(k for k in state if k.startswith("classifier.") or
                         (k.startswith("features.") and k.removeprefix("features.") not in own))
        # only the layers after conv5_3 may be absent from the model (VGG16 has none with weights)
        wanted = {k.removeprefix("features."): v for k, v in state.items() if k.startswith("features.")
                  and k.removeprefix("features.") in own}
        missing = sorted(f"features.{k}" for k in set(own) - set(wanted))
        unexpected = sorted(k for k in state if not k.startswith(("features.", "classifier.")))
        if missing or unexpected:
            parts = [f"{len(keys)} {what} keys {key_list(keys)}" for what, keys in
                     (("missing", missing), ("unexpected", unexpected)) if keys]
            raise CheckpointError(f"{source}: does not fit the VGG16 teacher (a torchvision VGG16 state dict): "
                                  + "; ".join(parts))
        wrong = [f"features.{k} {tuple(v.shape)} vs model {tuple(own[k].shape)}" for k, v in wanted.items()
                 if tuple(v.shape) != tuple(own[k].shape)]
        if wrong:
            raise CheckpointError(f"{source}: wrong shapes: {key_list(wrong)}")
        self.features.load_state_dict({k: v.to(own[k].dtype) for k, v in wanted.items()}, strict=True)
        if dropped:
            log.info("pretrained %s: dropped %d keys on purpose: %s", source, len(dropped), ", ".join(dropped))
        return {"dropped": dropped, "fresh": [f"head.{k}" for k in self.head.state_dict()]}


class ASPP(nn.Module):
    """detectron2's ASPP as the code configures it: 1x1; three depthwise-separable 3x3 at dilations
    6 / 12 / 18 (each conv BN + ReLU); an image-pool 1x1 with bias and no BN; concat -> 1x1 -> BN +
    ReLU -> dropout 0.1."""

    def __init__(self, *, in_channels: int, out_channels: int, dilations: Sequence[int] = (6, 12, 18)) -> None:
        super().__init__()

        def cbr(c_in: int, c_out: int, k: int = 1, d: int = 1, groups: int = 1) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(c_in, c_out, k, padding=d * (k // 2), dilation=d, groups=groups,
                                           bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))

        self.branches = nn.ModuleList([cbr(in_channels, out_channels)] + [
            nn.Sequential(cbr(in_channels, in_channels, 3, d, groups=in_channels), cbr(in_channels, out_channels))
            for d in dilations])
        self.pool = nn.Conv2d(in_channels, out_channels, 1, bias=True)
        self.project = cbr(out_channels * (len(dilations) + 2), out_channels)
        self.dropout = nn.Dropout(0.1)

    def forward(self, x: Tensor) -> Tensor:
        outs = [b(x) for b in self.branches]
        pooled = F.relu(self.pool(x.mean(dim=(2, 3), keepdim=True)))
        outs.append(pooled.expand(-1, -1, *x.shape[2:]))
        return self.dropout(self.project(torch.cat(outs, dim=1)))


class CattaneoVLAD(nn.Module):
    """NetVLAD of the code: input L2 per location, 1x1 assignment with bias, random centroids,
    intra-normalisation, L2; then Linear(K*C -> out, no bias) and BN1d. Not `models.netvlad.NetVLAD`:
    that projection has a bias (or BN + gating) and ends in L2."""

    def __init__(self, *, dim: int, clusters: int, out_dim: int) -> None:
        super().__init__()
        self.assign = nn.Linear(dim, clusters)
        self.centroids = nn.Parameter(torch.rand(clusters, dim))
        self.proj = nn.Linear(clusters * dim, out_dim, bias=False)
        self.bn = nn.BatchNorm1d(out_dim)
        self.clusters, self.out_dim, self.aggregate_cls = clusters, out_dim, False

    def forward(self, feats: TowerFeatures) -> TowerOutput:
        x = F.normalize(feats.tokens, dim=-1)  # (B, N, C)
        a = self.assign(x).softmax(dim=-1)  # (B, N, K)
        vlad = torch.einsum("bnk,bnc->bkc", a, x) - a.sum(dim=1).unsqueeze(-1) * self.centroids
        vlad = F.normalize(F.normalize(vlad, dim=-1).flatten(1), dim=-1)
        return TowerOutput(descriptor=self.bn(self.proj(vlad)), tokens=feats.tokens, saliency=None, assignment=a,
                           grid=feats.grid)


class CattaneoLidar(nn.Module):
    """The LiDAR student: voxels -> sparse net -> front view (x in channels) -> ASPP -> NetVLAD head."""

    def __init__(self, *, voxel_size: float, point_range: tuple[float, ...], max_points: int, max_voxels: int,
                 vfe_widths: Sequence[int], sparse_widths: Sequence[int], aspp_dim: int, clusters: int,
                 out_dim: int) -> None:
        super().__init__()
        z, y, x = cattaneo_front_view(voxel_size=voxel_size, point_range=point_range)
        if min(z, y, x) < 1:
            raise ValueError(f"voxel size {voxel_size} leaves no front view (grid {z} x {y} x {x}): use smaller voxels")
        self.voxel_size, self.point_range = (voxel_size,) * 3, tuple(point_range)
        self.max_points, self.max_voxels = max_points, max_voxels
        self.vfe = VoxelEncoder(widths=vfe_widths)
        w0, w1, w2 = sparse_widths
        self.net = nn.Sequential(
            subm(self.vfe.out_channels, w0), subm(w0, w0),
            strided(w0, w1), subm(w1, w1), subm(w1, w1),
            strided(w1, w2, stride=(1, 1, 2)), subm(w2, w2), subm(w2, w2),
            *[m for _ in range(2) for m in (strided(w2, w2, stride=(1, 1, 2)), subm(w2, w2), subm(w2, w2))],
            strided(w2, w2, stride=(1, 1, 2), kernel=(1, 1, 3), padding=0),
        )
        self.front = (z, y, x)
        self.aspp = ASPP(in_channels=w2 * x, out_channels=aspp_dim)
        self.grid_size = (z, y)
        self.has_cls = False
        self.head = CattaneoVLAD(dim=aspp_dim, clusters=clusters, out_dim=out_dim)

    def forward_features(self, neighborhoods: Tensor, centers: Tensor) -> TowerFeatures:
        batch = encode_clouds(centers, encoder=self.vfe, voxel_size=self.voxel_size, point_range=self.point_range,
                              max_points=self.max_points, max_voxels=self.max_voxels)
        grid = self.net(batch.voxels).dense()  # (B, C, Z, Y, X)
        b, c, z, y, x = grid.shape
        view = grid.permute(0, 1, 4, 2, 3).reshape(b, c * x, z, y)  # x folded into the channels
        feats = self.aspp(view)
        return TowerFeatures(tokens=feats.flatten(2).transpose(1, 2), scores=None, has_cls=False, grid=(z, y))

    def forward_head(self, feats: TowerFeatures) -> TowerOutput:
        return self.head(feats)

    def forward(self, neighborhoods: Tensor, centers: Tensor) -> TowerOutput:
        return self.forward_head(self.forward_features(neighborhoods, centers))


def cattaneo_towers(*, image_size: tuple[int, int], vgg_widths: Sequence[int], voxel_size: float,
                    point_range: tuple[float, ...], max_points: int, max_voxels: int, vfe_widths: Sequence[int],
                    sparse_widths: Sequence[int], aspp_dim: int, clusters: int, out_dim: int
                    ) -> tuple[VGGTeacher, CattaneoLidar]:
    image = VGGTeacher(image_size=image_size, widths=vgg_widths, out_dim=out_dim)
    lidar = CattaneoLidar(voxel_size=voxel_size, point_range=point_range, max_points=max_points,
                          max_voxels=max_voxels, vfe_widths=vfe_widths, sparse_widths=sparse_widths,
                          aspp_dim=aspp_dim, clusters=clusters, out_dim=out_dim)
    return image, lidar
