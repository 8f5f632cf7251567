"""LIP-Loc (Shubodh et al., WACV 2024; METHOD.md section 8) behind SaliencyI2PLoc's interface.

Two separate encoders of the same kind, chosen by `encoder`:
- "resnet50": timm ResNet-50, global average pool, 2048-d;
- "resnet18": timm ResNet-18 (512-d) -> Linear(512, 2048): not the paper's, a CPU-sized stand-in for
  the tiny / small presets (a from-scratch tiny ViT's embeddings start nearly identical across a
  batch, where the soft targets equal the softmax of the logits and the loss has no gradient;
  BatchNorm keeps a ResNet's embeddings apart);
- "vit": a timm-layout ViT (`models.image_tower.ImageTower`, all blocks trainable), its CLS
  token -> Linear(dim, 2048). At the paper preset (384 x 12 blocks, 6 heads, patch 16) this is
  ViT-S/16; smaller presets shrink it.
Each encoder is followed by a projection head Linear 2048 -> D -> GELU -> Linear D -> D ->
dropout 0.1 -> residual -> LayerNorm. The camera tower sees the image as the data layer gives
it; the LiDAR tower sees the cropped range image of the cloud (`models.range_image`),
computed here from the `centers` of the grouped submap (with `group_size = 1` and `point_tokens`
= `data.num_points`, every sampled point).

The towers have the interface of the SaliencyI2PLoc towers (forward_features gives the global
feature as a leading "class token" followed by the local features; forward_head runs the `head`),
so `models.i2ploc.SaliencyI2PLoc` holds them unchanged. Descriptors are the LayerNorm outputs,
not L2-normalised: the soft-target CLIP loss is defined on them (T = 1); retrieval normalises
them as it does for every family. There are no clusters: the assignment is one pseudo-cluster
per token, which keeps the diagnostics' cluster plots drawable.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Literal

import timm
import torch
from torch import Tensor, nn

from models.image_tower import CheckpointError, ImageTower
from models.range_image import lidar_input
from models.saliency import TowerOutput
from models.transformer import TowerFeatures

log = logging.getLogger(__name__)

EncoderKind = Literal["resnet50", "resnet18", "vit"]
ENCODER_DIM = 2048


class ProjectionHead(nn.Module):
    """Global feature -> descriptor: (Linear dim -> 2048 unless 2048-d), then LIP-Loc's projection
    p = proj(x), LayerNorm(p + dropout(fc(gelu(p)))) (the CLIP recipe)."""

    def __init__(self, *, in_dim: int, out_dim: int, dropout: float = 0.1) -> None:
        super().__init__()
        self.to_global: nn.Module = nn.Identity() if in_dim == ENCODER_DIM else nn.Linear(in_dim, ENCODER_DIM)
        self.proj = nn.Linear(ENCODER_DIM, out_dim)
        self.fc = nn.Linear(out_dim, out_dim)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(out_dim)
        self.out_dim = out_dim
        self.aggregate_cls = False  # the global feature is consumed, never aggregated with the local ones

    def project(self, x: Tensor) -> Tensor:
        p = self.proj(self.to_global(x))
        return self.norm(p + self.dropout(self.fc(nn.functional.gelu(p))))

    def forward(self, feats: TowerFeatures) -> TowerOutput:
        tokens = feats.tokens[:, 1:]
        assignment = torch.ones(*tokens.shape[:2], 1, dtype=tokens.dtype, device=tokens.device)
        return TowerOutput(descriptor=self.project(feats.tokens[:, 0]), tokens=tokens, saliency=None,
                           assignment=assignment, grid=feats.grid)


class LipTower(nn.Module):
    """One LIP-Loc side: (B, 3, H, W) -> encoder -> projection head. `lidar=True`: the input is a cloud."""

    def __init__(self, *, kind: EncoderKind, image_size: tuple[int, int], patch_size: int, dim: int, depth: int,
                 heads: int, mlp_ratio: float, out_dim: int, lidar: bool) -> None:
        super().__init__()
        self.kind, self.lidar = kind, lidar
        self.image_size = tuple(image_size)
        self.has_cls = False  # what SaliencyI2PLoc's summary asks: no class token is aggregated
        if kind in ("resnet50", "resnet18"):
            # pretrained=False: nothing downloads; weights come only from a local file (load_pretrained).
            self.backbone = timm.create_model(kind, pretrained=False, num_classes=0, global_pool="")
            h, w = image_size
            self.grid_size = (-(-h // 32), -(-w // 32))
            feat_dim = self.backbone.num_features
        elif kind == "vit":
            self.backbone = ImageTower(
                image_size=image_size, tokenizer="patch", patch_size=patch_size, dim=dim, depth=depth, heads=heads,
                mlp_ratio=mlp_ratio, trainable_blocks=depth, pool_grid=None, scores="none", score_heads="mean",
                score_weighting="normalized", aggregate_cls=False, token_l2=False, clusters=1, out_dim=1,
                aggregator="netvlad",
            )
            # ImageTower ends in a NetVLAD head that LIP-Loc does not use: drop it from the module
            # (so it is neither counted nor trained); forward_features never calls it.
            del self.backbone.head
            self.grid_size = self.backbone.grid_size
            feat_dim = dim
        else:
            raise ValueError(f"LIP-Loc encoder must be resnet50, resnet18 or vit, got {kind=}")
        self.head = ProjectionHead(in_dim=feat_dim, out_dim=out_dim)

    def _encode(self, x: Tensor) -> TowerFeatures:
        if self.kind != "vit":
            fmap = self.backbone(x)  # (B, C, h, w)
            local = fmap.flatten(2).transpose(1, 2)
            tokens = torch.cat([local.mean(dim=1, keepdim=True), local], dim=1)  # global average pool first
        else:
            tokens = self.backbone.forward_features(x, scores="none").tokens  # CLS first
        return TowerFeatures(tokens=tokens, scores=None, has_cls=True, grid=None if self.lidar else self.grid_size)

    def forward_features(self, *inputs: Tensor) -> TowerFeatures:
        """Camera: (image,). LiDAR: (neighborhoods, centers) -> the range image of the centres."""
        if not self.lidar:
            (image,) = inputs
            h, w = self.image_size
            if image.ndim != 4 or tuple(image.shape[1:]) != (3, h, w):
                raise ValueError(f"image must be (B, 3, {h}, {w}), got shape {tuple(image.shape)}")
            return self._encode(image)
        _, centers = inputs
        # The projection is geometry, not learned: no gradient flows to the points.
        with torch.no_grad():
            lidar = lidar_input(centers.float(), size=self.image_size).to(dtype=centers.dtype)
        return self._encode(lidar)

    def forward_head(self, feats: TowerFeatures) -> TowerOutput:
        return self.head(feats)

    def forward(self, *inputs: Tensor) -> TowerOutput:
        out = self.forward_head(self.forward_features(*inputs))
        if self.lidar:
            # Diagnostics colour each input point by its cluster: one pseudo-cluster per point.
            n = inputs[1].shape[1]
            out.assignment = torch.ones(out.assignment.shape[0], n, 1, dtype=out.assignment.dtype,
                                        device=out.assignment.device)
        return out

    def load_pretrained(self, state: Mapping[str, Tensor], *, source: str) -> dict[str, list[str]]:
        """A local timm state dict (ResNet-50 or ViT), strict; the classifier is dropped on purpose."""
        if self.kind == "vit":
            return self.backbone.load_timm_state_dict(state, source=source)  # resamples the position table
        return _load_strict(self.backbone, state, source=source, drop_prefix="fc.", what=f"timm's {self.kind}")


def _load_strict(module: nn.Module, state: Mapping[str, Tensor], *, source: str, drop_prefix: str, what: str
                 ) -> dict[str, list[str]]:
    own = module.state_dict()
    dropped = sorted(k for k in state if k.startswith(drop_prefix))
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own and k not in dropped]
    if missing or unexpected:
        raise CheckpointError(f"{source}: does not fit {what}: {len(missing)} missing keys "
                              f"({', '.join(missing[:4])}), {len(unexpected)} unexpected keys "
                              f"({', '.join(unexpected[:4])})")
    wrong = [f"{k} {tuple(state[k].shape)} vs model {tuple(v.shape)}" for k, v in own.items()
             if tuple(state[k].shape) != tuple(v.shape)]
    if wrong:
        raise CheckpointError(f"{source}: wrong shapes: {', '.join(wrong[:4])}")
    module.load_state_dict({k: state[k].to(dtype=v.dtype) for k, v in own.items()}, strict=True)
    if dropped:
        log.info("pretrained %s: dropped %d keys on purpose: %s", source, len(dropped), ", ".join(dropped))
    return {"dropped": dropped, "fresh": []}


def lip_loc_towers(*, encoder: EncoderKind, image_size: tuple[int, int], patch_size: int, dim: int, depth: int,
                   heads: int, mlp_ratio: float, out_dim: int) -> tuple[LipTower, LipTower]:
    """(camera tower, LiDAR tower): two separate encoders of the same kind and size."""
    h, w = image_size
    if w == 2 * h:
        # Equirectangular panoramas are 2:1; LIP-Loc was designed and published on a perspective camera.
        log.warning("lip_loc: image_size %dx%d looks like a panorama; LIP-Loc is a perspective-camera method "
                    "(the paper compares it on image_00): say which camera this row used", h, w)
    kw = dict(kind=encoder, image_size=image_size, patch_size=patch_size, dim=dim, depth=depth, heads=heads,
              mlp_ratio=mlp_ratio, out_dim=out_dim)
    return LipTower(**kw, lidar=False), LipTower(**kw, lidar=True)
