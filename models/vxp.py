"""VXP (3DV 2025) for KITTI (METHOD.md section 9): a DINO ViT teacher and a sparse-3-D-conv student.

Image teacher: a ViT (timm layout; ViT-S/8 at the paper preset) whose patch tokens, WITHOUT the
final LayerNorm, are the local map the student is aligned to; GeM + Linear 384 -> 256 give its
descriptor. 21,768,833 parameters at 224 x 224 (the final LayerNorm is a module, hence counted).
LiDAR student: hard voxels -> voxel encoder -> SubM / strided sparse convolutions to a grid of
stride 4 whose features are `image_dim` wide (the teacher's token width) -> kept sparse; its
descriptor is GeM over the voxels that project into the image + Linear. 5,891,457 parameters.

The student's features carry what the local alignment (stage 1, models/stage_losses.py) needs:
each output voxel's centre in metres, its cell in the teacher's token grid, its depth and
whether it is in the image. An output voxel o covers input cells 4o .. 4o + 3, so its centre
is the centre of that block (the code's voxel size x 110 / 28 approximates it: a known defect).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import torch
from timm.models.vision_transformer import VisionTransformer
from torch import Tensor, nn

from models.image_tower import CheckpointError, key_list
from models.saliency import TowerOutput
from models.transformer import TowerFeatures
from models.voxel_net import GeMLinearHead, VoxelEncoder, encode_clouds, pad_per_sample, strided, subm
from models.voxels import project_to_image

log = logging.getLogger(__name__)


class ViTTeacher(nn.Module):
    """timm ViT -> patch tokens before the final norm (B, h*w, C) -> GeM + Linear."""

    def __init__(self, *, image_size: tuple[int, int], patch_size: int, dim: int, depth: int, heads: int,
                 mlp_ratio: float, out_dim: int) -> None:
        super().__init__()
        # pretrained weights come only as a state dict (load_pretrained); timm builds ViT-S/8 itself
        self.vit = VisionTransformer(img_size=tuple(image_size), patch_size=patch_size, embed_dim=dim, depth=depth,
                                     num_heads=heads, mlp_ratio=mlp_ratio, qkv_bias=True, num_classes=0)
        self.image_size = tuple(image_size)
        self.grid_size = (image_size[0] // patch_size, image_size[1] // patch_size)
        self.has_cls = False
        self.head = GeMLinearHead(dim=dim, out_dim=out_dim)

    def forward_features(self, image: Tensor) -> TowerFeatures:
        h, w = self.image_size
        if image.ndim != 4 or tuple(image.shape[1:]) != (3, h, w):
            raise ValueError(f"image must be (B, 3, {h}, {w}), got shape {tuple(image.shape)}")
        v = self.vit
        x = v.norm_pre(v.patch_drop(v._pos_embed(v.patch_embed(image))))
        x = v.blocks(x)
        return TowerFeatures(tokens=x[:, v.num_prefix_tokens:], scores=None, has_cls=False, grid=self.grid_size)

    def forward_head(self, feats: TowerFeatures) -> TowerOutput:
        return self.head(feats)

    def forward(self, image: Tensor) -> TowerOutput:
        return self.forward_head(self.forward_features(image))

    def load_pretrained(self, state: Mapping[str, Tensor], *, source: str) -> dict[str, list[str]]:
        """A timm ViT state dict (e.g. DINO ViT-S/8), strictly; a classifier `head.*` is dropped (named)."""
        own = self.vit.state_dict()
        dropped = sorted(k for k in state if k.startswith("head.") and k not in own)
        kept = {k: v for k, v in state.items() if k not in dropped}
        missing, unexpected = sorted(set(own) - set(kept)), sorted(set(kept) - set(own))
        if missing or unexpected:
            parts = [f"{len(keys)} {what} keys {key_list(keys)}" for what, keys in
                     (("missing", missing), ("unexpected", unexpected)) if keys]
            raise CheckpointError(f"{source}: does not fit the ViT teacher (a timm ViT state dict): "
                                  + "; ".join(parts))
        wrong = [f"{k} {tuple(v.shape)} vs model {tuple(own[k].shape)}" for k, v in kept.items()
                 if tuple(v.shape) != tuple(own[k].shape)]
        if wrong:
            raise CheckpointError(f"{source}: wrong shapes: {key_list(wrong)}")
        self.vit.load_state_dict({k: v.to(own[k].dtype) for k, v in kept.items()}, strict=True)
        if dropped:
            log.info("pretrained %s: dropped %d keys on purpose: %s", source, len(dropped), ", ".join(dropped))
        return {"dropped": dropped, "fresh": [f"head.{k}" for k in self.head.state_dict()]}


@dataclass
class VoxelFeatures(TowerFeatures):
    """Padded per-sample voxel features plus what the local alignment reads, per real voxel."""

    pool_mask: Tensor | None = None  # (B, N) voxels the global head pools: the in-image ones
    mask: Tensor | None = None  # (B, N) real (not padding) rows
    cells: Tensor | None = None  # (B, N, 2) row, column in the teacher's token grid
    depth: Tensor | None = None  # (B, N) metres along the camera axis
    in_image: Tensor | None = None  # (B, N)


class VXPLidar(nn.Module):
    def __init__(self, *, voxel_size: Sequence[float], point_range: Sequence[float], max_points: int,
                 max_voxels: int, vfe_widths: Sequence[int], sparse_widths: Sequence[int], out_channels: int,
                 out_dim: int, token_grid: tuple[int, int], intrinsics: tuple[float, float, float, float]) -> None:
        super().__init__()
        self.voxel_size, self.point_range = tuple(voxel_size), tuple(point_range)
        self.max_points, self.max_voxels = max_points, max_voxels
        self.vfe = VoxelEncoder(widths=vfe_widths)
        w0, w1, w2, w3, w4 = sparse_widths
        self.net = nn.Sequential(
            subm(self.vfe.out_channels, w0), subm(w0, w0),
            strided(w0, w1), subm(w1, w2), subm(w2, w2),
            strided(w2, w3, stride=1), subm(w3, w4), subm(w4, w4),
            strided(w4, out_channels),
        )
        self.stride = 4  # two stride-2 convolutions
        self.token_grid, self.intrinsics = token_grid, intrinsics
        self.grid_size = None
        self.has_cls = False
        self.head = GeMLinearHead(dim=out_channels, out_dim=out_dim)

    def forward_features(self, neighborhoods: Tensor, centers: Tensor) -> VoxelFeatures:
        batch = encode_clouds(centers, encoder=self.vfe, voxel_size=self.voxel_size, point_range=self.point_range,
                              max_points=self.max_points, max_voxels=self.max_voxels)
        out = self.net(batch.voxels)
        size = torch.tensor(self.voxel_size, dtype=centers.dtype, device=centers.device)
        lo = torch.tensor(self.point_range[:3], dtype=centers.dtype, device=centers.device)
        # output cell o covers input cells s*o .. s*o + s - 1: its centre is that block's centre
        centre = lo + (out.coords[:, 1:].flip(1).to(centers.dtype) * self.stride + self.stride / 2) * size
        cells, depth, inside = project_to_image(centre, intrinsics=self.intrinsics, grid=self.token_grid)
        b = out.coords[:, 0]
        tokens, mask = pad_per_sample(out.features, b, out.batch_size)
        extra = torch.cat([cells.to(centers.dtype), depth.unsqueeze(1), inside.to(centers.dtype).unsqueeze(1)], 1)
        extra, _ = pad_per_sample(extra, b, out.batch_size)
        in_image = (extra[..., 3] > 0.5) & mask
        # a frame without an in-image voxel pools all its voxels (the code gives NaN there)
        pool = torch.where(in_image.any(dim=1, keepdim=True), in_image, mask)
        return VoxelFeatures(tokens=tokens, scores=None, has_cls=False, grid=None, pool_mask=pool, mask=mask,
                             cells=extra[..., :2].long(), depth=extra[..., 2], in_image=in_image)

    def forward_head(self, feats: TowerFeatures) -> VoxelOutput:
        out = self.head(feats)
        return VoxelOutput(**{f.name: getattr(out, f.name) for f in fields(TowerOutput)}, voxels=feats)

    def forward(self, neighborhoods: Tensor, centers: Tensor) -> VoxelOutput:
        return self.forward_head(self.forward_features(neighborhoods, centers))


@dataclass
class VoxelOutput(TowerOutput):
    """The student's output with its voxel features, which the local alignment stage reads."""

    voxels: VoxelFeatures | None = None


def vxp_towers(*, image_size: tuple[int, int], patch_size: int, dim: int, depth: int, heads: int, mlp_ratio: float,
               voxel_size: Sequence[float], point_range: Sequence[float], max_points: int, max_voxels: int,
               vfe_widths: Sequence[int], sparse_widths: Sequence[int], out_dim: int,
               intrinsics: tuple[float, float, float, float]) -> tuple[ViTTeacher, VXPLidar]:
    image = ViTTeacher(image_size=image_size, patch_size=patch_size, dim=dim, depth=depth, heads=heads,
                       mlp_ratio=mlp_ratio, out_dim=out_dim)
    lidar = VXPLidar(voxel_size=voxel_size, point_range=point_range, max_points=max_points, max_voxels=max_voxels,
                     vfe_widths=vfe_widths, sparse_widths=sparse_widths, out_channels=dim, out_dim=out_dim,
                     token_grid=image.grid_size, intrinsics=intrinsics)
    return image, lidar
