"""SaliencyI2PLoc: the dual-tower model, and `build_model`, the one place a ModelConfig becomes arguments.

The towers, their heads and the model take flat keyword arguments; no module sees the config.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn

from models.ae_spherical import ae_spherical_towers
from models.cattaneo import cattaneo_towers
from models.config import ModelConfig
from models.image_tower import ImageTower
from models.lip_loc import lip_loc_towers
from models.point_tower import PointTower
from models.saliency import TowerOutput
from models.transformer import ScoreMode
from models.vxp import vxp_towers

log = logging.getLogger(__name__)

# State-dict prefixes of checkpoints written before the aggregators moved into the towers' heads.
_LEGACY_PREFIXES = {"image_aggregator.": "image_tower.head.netvlad.", "point_aggregator.": "point_tower.head.netvlad."}


class SaliencyI2PLoc(nn.Module):
    """An image tower and a point tower, each ending in its own aggregator (not shared [paper])."""

    def __init__(self, *, image_tower: ImageTower, point_tower: PointTower, point_tokens: int, group_size: int) -> None:
        super().__init__()
        self.image_tower = image_tower
        self.point_tower = point_tower
        self.point_tokens = point_tokens  # G and k the point input must have (checked per call)
        self.group_size = group_size
        self._register_load_state_dict_pre_hook(_rename_legacy_keys)

    def encode_image(self, image: Tensor) -> TowerOutput:
        """image (B, 3, H, W), normalised -> TowerOutput."""
        return self.image_tower(image)

    def encode_points(self, neighborhoods: Tensor, centers: Tensor) -> TowerOutput:
        """neighborhoods (B, G, k, 3) centred, centers (B, G, 3) -> TowerOutput."""
        g, k = self.point_tokens, self.group_size
        if neighborhoods.ndim != 4 or tuple(neighborhoods.shape[1:]) != (g, k, 3):
            raise ValueError(
                f"neighborhoods must be (B, {g}, {k}, 3) for point_tokens={g}, group_size={k}, "
                f"got shape {tuple(neighborhoods.shape)}"
            )
        return self.point_tower(neighborhoods, centers)

    def forward(self, image: Tensor, neighborhoods: Tensor, centers: Tensor) -> tuple[TowerOutput, TowerOutput]:
        return self.encode_image(image), self.encode_points(neighborhoods, centers)

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters per optimiser group: "image" (ViT), "point" (encoder), "aggregator" (both heads)."""
        heads = {id(p) for t in (self.image_tower, self.point_tower) for p in t.head.parameters()}

        def trainable(module: nn.Module, *, head: bool) -> list[nn.Parameter]:
            return [p for p in module.parameters() if p.requires_grad and (id(p) in heads) == head]

        return {
            "image": trainable(self.image_tower, head=False),
            "point": trainable(self.point_tower, head=False),
            "aggregator": trainable(self.image_tower, head=True) + trainable(self.point_tower, head=True),
        }


def _rename_legacy_keys(state: dict[str, Any], prefix: str, *args: Any) -> None:
    for key in [k for k in state if k.startswith(prefix)]:
        rest = key[len(prefix):]
        for old, new in _LEGACY_PREFIXES.items():
            if rest.startswith(old):
                state[prefix + new + rest[len(old):]] = state.pop(key)


def score_mode(cfg: ModelConfig) -> ScoreMode:
    """What the last block hands the heads: nothing (Attn off), its attention, or the [code] proxy."""
    if not cfg.saliency:
        return "none"
    return "attention" if cfg.saliency_source == "attention" else "code_proxy"


def build_model(cfg: ModelConfig, *, pretrained: Mapping[str, Tensor] | None = None) -> SaliencyI2PLoc:
    """The model of `cfg`, with `pretrained` (the state dict of the file `cfg.pretrained` names) loaded
    strictly into the towers the family starts from it (dropped keys named).

    No file is read here (orchestrator.weights reads it): a config naming a file without its state
    is an error rather than a silently random start.
    """
    if (cfg.pretrained is None) != (pretrained is None):
        raise ValueError(f"model.pretrained={cfg.pretrained!r} needs its state dict and only then: "
                         f"got {'none' if pretrained is None else 'one'} (orchestrator.weights.build_model reads it)")
    state = pretrained
    if cfg.family != "saliencyi2ploc":
        return _build_baseline(cfg, state)
    scores = score_mode(cfg)
    head = dict(score_heads=cfg.saliency_heads, score_weighting=cfg.saliency_weighting,
                aggregate_cls=cfg.aggregate_cls, clusters=cfg.clusters, out_dim=cfg.descriptor_dim,
                aggregator=cfg.aggregator)
    image_tower = ImageTower(
        image_size=cfg.image_size, tokenizer=cfg.image_tokenizer, patch_size=cfg.patch_size, dim=cfg.image_dim,
        depth=cfg.image_depth, heads=cfg.image_heads, mlp_ratio=cfg.mlp_ratio,
        trainable_blocks=cfg.image_trainable_blocks, pool_grid=cfg.spherical_pool_grid, scores=scores,
        token_l2=cfg.image_token_l2, attention=cfg.attention, **head,
    )
    point_tower = PointTower(
        widths=cfg.pointnet_widths, tokenizer_l2=cfg.point_tokenizer_l2, dim=cfg.point_dim, depth=cfg.point_depth,
        heads=cfg.point_heads, mlp_ratio=cfg.mlp_ratio, cls_token=cfg.point_cls_token, scores=scores,
        attention=cfg.attention, **head,
    )
    model = SaliencyI2PLoc(image_tower=image_tower, point_tower=point_tower, point_tokens=cfg.point_tokens,
                           group_size=cfg.group_size)
    if state is not None:
        model.image_tower.load_timm_state_dict(state, source=cfg.pretrained)
    return model


def _build_baseline(cfg: ModelConfig, state: Mapping[str, Tensor] | None) -> SaliencyI2PLoc:
    """AE-Spherical / LIP-Loc towers (METHOD.md section 8) in the same container and interface."""
    if cfg.family == "ae_spherical":
        image_tower, point_tower = ae_spherical_towers(
            image_size=cfg.image_size, image_widths=cfg.ae_image_widths, point_widths=cfg.ae_point_widths,
            stn_widths=cfg.ae_stn_widths, clusters=cfg.clusters, out_dim=cfg.descriptor_dim)
        loaded = (image_tower,)  # a torchvision ResNet-18 into the SphereResNet
    elif cfg.family == "lip_loc":
        image_tower, point_tower = lip_loc_towers(
            encoder=cfg.lip_encoder, image_size=cfg.image_size, patch_size=cfg.patch_size, dim=cfg.image_dim,
            depth=cfg.image_depth, heads=cfg.image_heads, mlp_ratio=cfg.mlp_ratio, out_dim=cfg.descriptor_dim)
        loaded = (image_tower, point_tower)  # LIP-Loc starts both encoders from the same weights
    elif cfg.family == "cattaneo":
        image_tower, point_tower = cattaneo_towers(
            image_size=cfg.image_size, vgg_widths=cfg.cattaneo_vgg_widths, voxel_size=cfg.cattaneo_voxel_size,
            point_range=cfg.cattaneo_range, max_points=cfg.cattaneo_max_points, max_voxels=cfg.cattaneo_max_voxels,
            vfe_widths=cfg.cattaneo_vfe_widths, sparse_widths=cfg.cattaneo_sparse_widths,
            aspp_dim=cfg.cattaneo_aspp_dim, clusters=cfg.cattaneo_clusters, out_dim=cfg.descriptor_dim)
        loaded = (image_tower,)  # a torchvision VGG16 into the teacher
    else:
        image_tower, point_tower = vxp_towers(
            image_size=cfg.image_size, patch_size=cfg.patch_size, dim=cfg.image_dim, depth=cfg.image_depth,
            heads=cfg.image_heads, mlp_ratio=cfg.mlp_ratio, voxel_size=cfg.vxp_voxel_size, point_range=cfg.vxp_range,
            max_points=cfg.vxp_max_points, max_voxels=cfg.vxp_max_voxels, vfe_widths=cfg.vxp_vfe_widths,
            sparse_widths=cfg.vxp_sparse_widths, out_dim=cfg.descriptor_dim, intrinsics=cfg.vxp_intrinsics)
        loaded = (image_tower,)  # a timm ViT (DINO ViT-S/8) into the teacher
    model = SaliencyI2PLoc(image_tower=image_tower, point_tower=point_tower, point_tokens=cfg.point_tokens,
                           group_size=cfg.group_size)
    if state is not None:
        for tower in loaded:
            tower.load_pretrained(state, source=cfg.pretrained)
    return model


def _count(params: list[nn.Parameter]) -> dict[str, int]:
    return {"trainable": sum(p.numel() for p in params if p.requires_grad), "total": sum(p.numel() for p in params)}


def model_summary(model: SaliencyI2PLoc) -> dict[str, Any]:
    """Parameter counts per module, tokens per tower and descriptor size (plain data, for the CLI)."""
    modules = {}
    for name, tower in (("image", model.image_tower), ("point", model.point_tower)):
        head = {id(p) for p in tower.head.parameters()}
        modules[f"{name}_encoder"] = _count([p for p in tower.parameters() if id(p) not in head])
        modules[f"{name}_aggregator"] = _count(list(tower.head.parameters()))

    def add(*names: str) -> dict[str, int]:
        return {k: sum(modules[n][k] for n in names) for k in ("trainable", "total")}

    grid = model.image_tower.grid_size
    image_cls = int(model.image_tower.head.aggregate_cls)
    point_cls = int(model.point_tower.head.aggregate_cls and model.point_tower.has_cls)
    return {
        "modules": modules,
        "towers": {
            "image": add("image_encoder", "image_aggregator"),
            "point": add("point_encoder", "point_aggregator"),
        },
        "total": add(*modules),
        "tokens": {
            # Aggregated local features per sample (the transformer sees one more with a CLS).
            "image": grid[0] * grid[1] + image_cls,
            "point": model.point_tokens + point_cls,
        },
        "image_grid": list(grid),
        "group_size": model.group_size,
        # LIP-Loc's projection head has no NetVLAD: it carries its own out_dim.
        "descriptor_dim": getattr(model.image_tower.head, "out_dim", None) or model.image_tower.head.netvlad.out_dim,
    }
