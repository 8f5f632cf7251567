"""SaliencyI2PLoc: the dual-tower model assembled from a ModelConfig.

`build_model` is the one place a ModelConfig becomes flat constructor arguments; the towers
and the aggregator never see the config object.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.config import ModelConfig
from models.image_tower import ImageTower, ScoreMode, TowerFeatures, read_checkpoint
from models.netvlad import NetVLAD
from models.point_tower import PointTower, group_points

log = logging.getLogger(__name__)


@dataclass
class TowerOutput:
    descriptor: Tensor  # (B, D_g), L2-normalised
    tokens: Tensor  # (B, N, D) local features that were aggregated
    saliency: Tensor | None  # (B, N) weights used in NetVLAD (None when saliency is off)
    assignment: Tensor  # (B, N, K) NetVLAD soft assignment
    grid: tuple[int, int] | None  # (h, w) token grid of the image tower (None for points)


def saliency_weights(scores: Tensor, *, heads: str, weighting: str) -> Tensor:
    """Per-head last-block attention (B, heads, N) -> NetVLAD weights (B, N).

    "normalized": weights with mean 1 over the tokens, so uniform attention is plain NetVLAD
    exactly and only the relative attention matters. "sigmoid" [code]: sigmoid of the score.
    """
    s = scores.mean(dim=1) if heads == "mean" else scores.sum(dim=1)  # (B, N)
    if weighting == "normalized":
        # Attention is non-negative and sums to > 0 over tokens; the clamp only guards underflow.
        return s / s.mean(dim=-1, keepdim=True).clamp_min(torch.finfo(s.dtype).tiny)
    return torch.sigmoid(s)


class SaliencyI2PLoc(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.image_tower = ImageTower(
            image_size=cfg.image_size,
            tokenizer=cfg.image_tokenizer,
            patch_size=cfg.patch_size,
            dim=cfg.image_dim,
            depth=cfg.image_depth,
            heads=cfg.image_heads,
            mlp_ratio=cfg.mlp_ratio,
            trainable_blocks=cfg.image_trainable_blocks,
            pool_grid=cfg.spherical_pool_grid,
        )
        self.point_tower = PointTower(
            widths=cfg.pointnet_widths,
            tokenizer_l2=cfg.point_tokenizer_l2,
            dim=cfg.point_dim,
            depth=cfg.point_depth,
            heads=cfg.point_heads,
            mlp_ratio=cfg.mlp_ratio,
            cls_token=cfg.point_cls_token,
        )
        # One aggregator per tower, not shared [paper].
        self.image_aggregator = NetVLAD(
            dim=cfg.image_dim, clusters=cfg.clusters, out_dim=cfg.descriptor_dim, variant=cfg.aggregator
        )
        self.point_aggregator = NetVLAD(
            dim=cfg.point_dim, clusters=cfg.clusters, out_dim=cfg.descriptor_dim, variant=cfg.aggregator
        )

    @property
    def _score_mode(self) -> ScoreMode:
        if not self.cfg.saliency:
            return "none"
        return "attention" if self.cfg.saliency_source == "attention" else "detached"

    def group(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """points (B, N, 3) -> (neighborhoods (B, G, k, 3), centers (B, G, 3)) with this model's G and k."""
        return group_points(points, num_groups=self.cfg.point_tokens, group_size=self.cfg.group_size)

    def encode_image(self, image: Tensor) -> TowerOutput:
        """image (B, 3, H, W), normalised -> TowerOutput."""
        h, w = self.cfg.image_size
        if image.ndim != 4 or tuple(image.shape[1:]) != (3, h, w):
            raise ValueError(f"image must be (B, 3, {h}, {w}), got shape {tuple(image.shape)}")
        feats = self.image_tower(image, scores=self._score_mode)
        return self._aggregate(feats, self.image_aggregator, l2=self.cfg.image_token_l2)

    def encode_points(self, neighborhoods: Tensor, centers: Tensor) -> TowerOutput:
        """neighborhoods (B, G, k, 3) centred, centers (B, G, 3) -> TowerOutput."""
        g, k = self.cfg.point_tokens, self.cfg.group_size
        if neighborhoods.ndim != 4 or tuple(neighborhoods.shape[1:]) != (g, k, 3):
            raise ValueError(
                f"neighborhoods must be (B, {g}, {k}, 3) for point_tokens={g}, group_size={k}, "
                f"got shape {tuple(neighborhoods.shape)}"
            )
        feats = self.point_tower(neighborhoods, centers, scores=self._score_mode)
        return self._aggregate(feats, self.point_aggregator, l2=False)

    def forward(self, image: Tensor, neighborhoods: Tensor, centers: Tensor) -> tuple[TowerOutput, TowerOutput]:
        return self.encode_image(image), self.encode_points(neighborhoods, centers)

    def _aggregate(self, feats: TowerFeatures, aggregator: NetVLAD, *, l2: bool) -> TowerOutput:
        tokens, scores = feats.tokens, feats.scores
        if feats.has_cls and not self.cfg.aggregate_cls:
            tokens = tokens[:, 1:]
            scores = scores[..., 1:] if scores is not None else None
        if l2:
            tokens = F.normalize(tokens, dim=-1)
        weights = None
        if scores is not None:
            weights = saliency_weights(scores, heads=self.cfg.saliency_heads, weighting=self.cfg.saliency_weighting)
        descriptor, assignment = aggregator(tokens, weights)
        return TowerOutput(descriptor=descriptor, tokens=tokens, saliency=weights, assignment=assignment, grid=feats.grid)

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters per optimiser group: "image" (ViT), "point" (encoder), "aggregator" (both)."""

        def trainable(*modules: nn.Module) -> list[nn.Parameter]:
            return [p for m in modules for p in m.parameters() if p.requires_grad]

        return {
            "image": trainable(self.image_tower),
            "point": trainable(self.point_tower),
            "aggregator": trainable(self.image_aggregator, self.point_aggregator),
        }


def build_model(cfg: ModelConfig) -> SaliencyI2PLoc:
    """The model of `cfg`; loads `cfg.pretrained` into the image tower if set (strict, names dropped keys)."""
    # Read the file first: a wrong path fails before the (large) model is built.
    state = read_checkpoint(cfg.pretrained) if cfg.pretrained else None
    model = SaliencyI2PLoc(cfg)
    if state is not None:
        model.image_tower.load_timm_state_dict(state, source=cfg.pretrained)
    return model


def _count(module: nn.Module) -> dict[str, int]:
    params = list(module.parameters())
    return {"trainable": sum(p.numel() for p in params if p.requires_grad), "total": sum(p.numel() for p in params)}


def model_summary(model: SaliencyI2PLoc) -> dict[str, Any]:
    """Parameter counts per module, tokens per tower and descriptor size (plain data, for the CLI)."""
    cfg = model.cfg
    modules = {
        "image_encoder": _count(model.image_tower),
        "image_aggregator": _count(model.image_aggregator),
        "point_encoder": _count(model.point_tower),
        "point_aggregator": _count(model.point_aggregator),
    }

    def add(*names: str) -> dict[str, int]:
        return {k: sum(modules[n][k] for n in names) for k in ("trainable", "total")}

    grid = model.image_tower.grid_size
    keep_cls = int(cfg.aggregate_cls)
    return {
        "modules": modules,
        "towers": {
            "image": add("image_encoder", "image_aggregator"),
            "point": add("point_encoder", "point_aggregator"),
        },
        "total": add(*modules),
        "tokens": {
            # Aggregated local features per sample (the transformer sees one more with a CLS).
            "image": grid[0] * grid[1] + keep_cls,
            "point": cfg.point_tokens + (keep_cls if cfg.point_cls_token else 0),
        },
        "image_grid": list(grid),
        "group_size": cfg.group_size,
        "descriptor_dim": cfg.descriptor_dim,
    }
