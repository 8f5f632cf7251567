"""Typed configuration of the SaliencyI2PLoc model family and its losses.

Every field is read by the model or the loss (a test builds each switch and checks that it
changes something). `[paper]` / `[code]` mark where the paper and the released code differ;
the paper's behaviour is the default and the released code's is a selectable variant.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    TypeAdapter,
    create_model,
    model_validator,
)


class Strict(BaseModel):
    """The project's one pydantic base: unknown keys are errors, configs are immutable values."""

    model_config = ConfigDict(extra="forbid", frozen=True)


Size = Annotated[int, Field(ge=1)]  # a width, count or side length: never 0 or negative
Size2 = tuple[Size, Size]
Metres = Annotated[float, Field(gt=0)]


class _FamilyBase(Strict):
    """What every family reads: the input sizes the data layer builds, the descriptor, the weights file.

    The point input is the grouped submap (`point_tokens` FPS centres x `group_size` neighbours);
    the families that see a plain cloud (every baseline) read the centres, with group_size = 1.
    """

    image_size: Size2 = (512, 1024)  # (H, W) the data layer resizes images to
    point_tokens: Size = 3072  # G: FPS centres (the baselines' cloud)
    group_size: Size = 32  # k: neighbours per group, centre included
    descriptor_dim: Size = 256  # D_g, output descriptor size
    pretrained: str | None = None  # a local state dict for the family's image side; nothing downloads


class ModelConfig(_FamilyBase):
    """SaliencyI2PLoc (METHOD.md sections 1-5), `family: saliencyi2ploc`."""

    family: Literal["saliencyi2ploc"] = "saliencyi2ploc"
    # --- image tower (ViT, timm layout) ---
    image_tokenizer: Literal["patch", "spherical"] = "patch"  # "spherical" = SphereCNN hybrid stem
    patch_size: int = Field(16, ge=2)  # patch tokenizer stride; the spherical stem reaches the same grid
    image_dim: int = Field(384, ge=8)
    image_depth: int = Field(12, ge=1)
    image_heads: int = Field(6, ge=1)
    image_trainable_blocks: int = Field(4, ge=0)  # last k ViT blocks train, earlier ones are frozen
    image_token_l2: bool = False  # [code] L2-normalise each image token before aggregation
    spherical_pool_grid: Size2 | None = None  # [code] avg-pool the stem's grid, e.g. (14, 14)

    # --- point tower ---
    pointnet_widths: tuple[Size, Size, Size, Size] = (128, 256, 512, 1024)  # mini-PointNet channels
    point_tokenizer_l2: bool = False  # [code] L2-normalise before and after the token projection
    point_dim: int = Field(384, ge=8)
    point_depth: int = Field(12, ge=1)
    point_heads: int = Field(3, ge=1)
    point_cls_token: bool = False  # [paper] no class token; [code] one, with its own position

    mlp_ratio: float = Field(4.0, gt=0)
    # Attention kernel of both towers' blocks: "sdpa" (fused), "math" (explicit softmax(QK^T)V) or
    # "auto": math on a CPU in bf16 up to 512 tokens (measured faster there), SDPA otherwise, so fp32
    # runs are unchanged (models/transformer.py). It enters config hashes only when set.
    attention: Literal["auto", "sdpa", "math"] = "auto"

    # --- saliency-guided aggregation ("Attn") ---
    saliency: bool = True
    # Scores are the last block's attention: the CLS row with a class token, else the attention each
    # token receives (column mean). "code_proxy" = the same scores detached (no gradient) [code];
    # the released code's full behaviour is code_proxy + heads "sum" + weighting "sigmoid".
    saliency_source: Literal["attention", "code_proxy"] = "attention"
    saliency_heads: Literal["mean", "sum"] = "mean"  # reduction over heads (only sigmoid weighting tells them apart)
    saliency_weighting: Literal["normalized", "sigmoid"] = "normalized"  # mean-1 weights / [code] sigmoid
    aggregate_cls: bool = False  # [code] keep the CLS token in the aggregated set (each tower that has one)

    # --- NetVLAD ---
    aggregator: Literal["netvlad", "loupe"] = "loupe"  # loupe = released-code variant (BN logits, gating)
    clusters: Size = 64  # K

    @model_validator(mode="after")
    def _check(self) -> ModelConfig:
        h, w = self.image_size
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image_size {self.image_size} must be a multiple of patch_size={self.patch_size}")
        if self.image_dim % self.image_heads:
            raise ValueError(f"image_dim={self.image_dim} must be divisible by image_heads={self.image_heads}")
        if self.point_dim % self.point_heads:
            raise ValueError(f"point_dim={self.point_dim} must be divisible by point_heads={self.point_heads}")
        if self.image_tokenizer == "spherical" and self.patch_size & (self.patch_size - 1):
            raise ValueError(
                f"the spherical tokenizer halves the grid per stage: patch_size must be a power of 2, got {self.patch_size}"
            )
        if self.spherical_pool_grid is not None:
            if self.image_tokenizer != "spherical":
                raise ValueError("spherical_pool_grid needs image_tokenizer='spherical' (set it to null otherwise)")
            gh, gw = h // self.patch_size, w // self.patch_size
            ph, pw = self.spherical_pool_grid
            if not (1 <= ph <= gh and 1 <= pw <= gw):
                raise ValueError(f"spherical_pool_grid {self.spherical_pool_grid} must fit in the token grid ({gh}, {gw})")
        if self.image_trainable_blocks > self.image_depth:
            raise ValueError(
                f"image_trainable_blocks={self.image_trainable_blocks} exceeds image_depth={self.image_depth}"
            )
        return self


class AESphericalConfig(_FamilyBase):
    """AE-Spherical (and SCNN-Contrast with loss.kind=infonce), METHOD.md section 8b: the `point_tokens`
    FPS centres are its cloud (set group_size=1); `pretrained` is a torchvision ResNet-18."""

    family: Literal["ae_spherical"] = "ae_spherical"
    clusters: Size = 64
    ae_image_widths: tuple[Size, Size, Size, Size] = (64, 128, 256, 512)  # SphereResNet-18 stage widths
    ae_point_widths: tuple[Size, Size, Size, Size, Size] = (64, 64, 64, 128, 1024)  # PointNetVLAD per-point convs
    ae_stn_widths: tuple[Size, Size, Size, Size, Size] = (64, 128, 1024, 512, 256)  # STN convs and hidden Linears

    @model_validator(mode="after")
    def _check(self) -> AESphericalConfig:
        h, w = self.image_size
        if h % 32 or w % 32:
            raise ValueError(f"ae_spherical's SphereResNet has output stride 32: image_size {self.image_size} "
                             "must be a multiple of 32")
        return self


class LipLocConfig(_FamilyBase):
    """LIP-Loc, METHOD.md section 8b: `pretrained` (a timm checkpoint) goes into both encoders; the
    "vit" encoder reads patch_size, image_dim/depth/heads and mlp_ratio (ViT-S/16 at the paper preset)."""

    family: Literal["lip_loc"] = "lip_loc"
    # resnet18 is not the paper's: a CPU-sized stand-in for the tiny / small presets (models/lip_loc.py).
    lip_encoder: Literal["resnet50", "resnet18", "vit"] = "resnet50"
    patch_size: int = Field(16, ge=2)
    image_dim: int = Field(384, ge=8)
    image_depth: int = Field(12, ge=1)
    image_heads: int = Field(6, ge=1)
    mlp_ratio: float = Field(4.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> LipLocConfig:
        h, w = self.image_size
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image_size {self.image_size} must be a multiple of patch_size={self.patch_size}")
        if self.image_dim % self.image_heads:
            raise ValueError(f"image_dim={self.image_dim} must be divisible by image_heads={self.image_heads}")
        return self


class _VoxelFamily(_FamilyBase):
    """The voxelised-LiDAR families of KITTI Tab. 3 (METHOD.md section 9): the cloud is the
    `point_tokens` FPS centres (set group_size=1), in the sensor frame (x forward, y left, z up)."""

    @model_validator(mode="after")
    def _check_range(self) -> _VoxelFamily:
        prefix = self.family
        lo, hi = getattr(self, f"{prefix}_range")[:3], getattr(self, f"{prefix}_range")[3:]
        if any(b <= a for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"{prefix}_range {getattr(self, f'{prefix}_range')} must be (x0, y0, z0, x1, y1, z1) "
                             "with each upper bound above its lower one")
        return self


class CattaneoConfig(_VoxelFamily):
    """Cattaneo et al. (ICRA 2020) as the VXP code builds it: VGG16 teacher, sparse-3D-conv student."""

    family: Literal["cattaneo"] = "cattaneo"
    image_size: Size2 = (240, 720)  # the whole image_2 frame, resized
    cattaneo_vgg_widths: tuple[Size, Size, Size, Size, Size] = (64, 128, 256, 512, 512)  # VGG16 stages
    cattaneo_voxel_size: Metres = 0.75  # cubic voxels
    cattaneo_range: tuple[float, float, float, float, float, float] = (0.0, -25.0, -25.0, 50.0, 25.0, 25.0)
    cattaneo_max_points: Size = 35  # per voxel, first come first served
    cattaneo_max_voxels: Size = 10000
    cattaneo_vfe_widths: tuple[Size, Size] = (32, 128)  # voxel encoder: 6 -> 32 (concat 64) -> 128
    cattaneo_sparse_widths: tuple[Size, Size, Size] = (16, 32, 64)  # stem, first stride, the rest
    cattaneo_aspp_dim: Size = 512
    cattaneo_clusters: Size = 64  # NetVLAD K over the ASPP's 512-d front view

    @model_validator(mode="after")
    def _check(self) -> CattaneoConfig:
        z, y, x = cattaneo_front_view(voxel_size=self.cattaneo_voxel_size, point_range=self.cattaneo_range)
        if min(z, y, x) < 1:
            raise ValueError(f"cattaneo_voxel_size={self.cattaneo_voxel_size} leaves no front view: the student's "
                             f"last grid would be {z} x {y} x {x} (it needs >= 17 cells along x; use smaller voxels)")
        return self


def _conv_out(n: int, *, kernel: int, stride: int, padding: int) -> int:
    return (n + 2 * padding - kernel) // stride + 1


def cattaneo_front_view(*, voxel_size: float, point_range: tuple[float, ...]) -> tuple[int, int, int]:
    """(Z, Y, X) of the Cattaneo student's last sparse grid: one stride-2 convolution, three of stride
    2 along x, then the kernel-3 stride-2 output convolution along x (METHOD.md section 9)."""
    z, y, x = (round((point_range[i + 3] - point_range[i]) / voxel_size) for i in (2, 1, 0))
    z, y, x = (_conv_out(n, kernel=3, stride=2, padding=1) for n in (z, y, x))
    for _ in range(3):
        x = _conv_out(x, kernel=3, stride=2, padding=1)
    return z, y, _conv_out(x, kernel=3, stride=2, padding=0)


class VXPConfig(_VoxelFamily):
    """VXP (3DV 2025): DINO ViT-S/8 teacher, sparse-3D-conv student aligned voxel-to-pixel."""

    family: Literal["vxp"] = "vxp"
    image_size: Size2 = (224, 224)
    patch_size: int = Field(8, ge=2)
    image_dim: int = Field(384, ge=8)  # also the student's output width (it regresses the tokens)
    image_depth: int = Field(12, ge=1)
    image_heads: int = Field(6, ge=1)
    mlp_ratio: float = Field(4.0, gt=0)
    vxp_voxel_size: tuple[Metres, Metres, Metres] = (0.4, 0.4, 0.2)
    vxp_range: tuple[float, float, float, float, float, float] = (0.0, -22.0, -4.0, 44.0, 22.0, 18.0)
    vxp_max_points: Size = 35
    vxp_max_voxels: Size = 10000
    vxp_vfe_widths: tuple[Size, Size, Size] = (16, 64, 128)  # 6 -> 16 (concat 32) -> 64 (concat 128) -> 128
    vxp_sparse_widths: tuple[Size, Size, Size, Size, Size] = (16, 32, 64, 128, 256)
    # (fx, fy, cx, cy) over the image width / height: KITTI image_2's P2 (sequence 00) by default
    vxp_intrinsics: tuple[Metres, Metres, float, float] = (0.579255, 1.911851, 0.489277, 0.492595)

    @model_validator(mode="after")
    def _check(self) -> VXPConfig:
        h, w = self.image_size
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image_size {self.image_size} must be a multiple of patch_size={self.patch_size}")
        if self.image_dim % self.image_heads:
            raise ValueError(f"image_dim={self.image_dim} must be divisible by image_heads={self.image_heads}")
        return self


FAMILY_CONFIGS: dict[str, type[_FamilyBase]] = {
    "saliencyi2ploc": ModelConfig, "ae_spherical": AESphericalConfig, "lip_loc": LipLocConfig,
    "cattaneo": CattaneoConfig, "vxp": VXPConfig,
}
FAMILIES: tuple[str, ...] = tuple(FAMILY_CONFIGS)
DEFAULT_FAMILY = "saliencyi2ploc"


def _family_of(value: Any) -> str | None:
    if isinstance(value, Mapping):
        return value.get("family", DEFAULT_FAMILY)
    return getattr(value, "family", None)


# The `model` section: one config class per family, chosen by `family` (absent = saliencyi2ploc), so a
# key the chosen family does not read is an unknown key of that section.
AnyModelConfig = Annotated[
    Annotated[ModelConfig, Tag("saliencyi2ploc")] | Annotated[AESphericalConfig, Tag("ae_spherical")]
    | Annotated[LipLocConfig, Tag("lip_loc")] | Annotated[CattaneoConfig, Tag("cattaneo")]
    | Annotated[VXPConfig, Tag("vxp")],
    Discriminator(_family_of),
]
_ADAPTER: TypeAdapter = TypeAdapter(AnyModelConfig)


def family_keys(family: str) -> tuple[str, ...]:
    """The keys the family's config has (what it reads); every family's for an unknown name."""
    if family in FAMILY_CONFIGS:
        return tuple(FAMILY_CONFIGS[family].model_fields)
    return tuple(dict.fromkeys(k for cls in FAMILY_CONFIGS.values() for k in cls.model_fields))


# Every family's keys as one section, for checking a dotted key before the family is known.
ModelKeys: type[BaseModel] = create_model(
    "ModelKeys", __base__=Strict, **{k: (Any, None) for k in dict.fromkeys(
        k for cls in FAMILY_CONFIGS.values() for k in cls.model_fields)})


def model_config(**values: Any) -> ModelConfig | AESphericalConfig | LipLocConfig | CattaneoConfig | VXPConfig:
    """The config of `values["family"]` (default saliencyi2ploc), validated."""
    return _ADAPTER.validate_python(values)


def preset_model(preset: str, family: str = DEFAULT_FAMILY, **overrides: Any) -> Any:
    """The family's config at a preset: the preset's keys that the family reads, then `overrides`."""
    keys = set(family_keys(family))
    base = {k: v for k, v in MODEL_PRESETS[preset].items() if k in keys}
    return model_config(**{**base, "family": family, **overrides})


# The keys of the one ModelConfig class that existed before the split by family (commit 31f4994),
# in which every family's config carried every key; `hash_view` rebuilds that form for the hash.
_LEGACY_FAMILIES = ("saliencyi2ploc", "ae_spherical", "lip_loc")
_LEGACY_KEYS = (
    "image_size", "image_tokenizer", "patch_size", "image_dim", "image_depth", "image_heads", "image_trainable_blocks",
    "image_token_l2", "spherical_pool_grid", "pretrained", "point_tokens", "group_size", "pointnet_widths",
    "point_tokenizer_l2", "point_dim", "point_depth", "point_heads", "point_cls_token", "mlp_ratio", "attention",
    "saliency", "saliency_source", "saliency_heads", "saliency_weighting", "aggregate_cls", "aggregator", "clusters",
    "descriptor_dim", "family", "ae_image_widths", "ae_point_widths", "ae_stn_widths", "lip_encoder",
)


def hash_view(cfg: Any, *, preset: str) -> dict[str, Any]:
    """The model section as config hashes see it (JSON values).

    The three families that shared one class keep the hash they had: each key their class no
    longer has takes the value the preset gave it then (else its default), as the old class did.
    Newer families hash their own keys.
    """
    own = cfg.model_dump(mode="json")
    if cfg.family not in _LEGACY_FAMILIES:
        return own
    out: dict[str, Any] = {}
    for key in _LEGACY_KEYS:
        if key in own:
            out[key] = own[key]
            continue
        owner = next(FAMILY_CONFIGS[f] for f in _LEGACY_FAMILIES if key in FAMILY_CONFIGS[f].model_fields)
        value = MODEL_PRESETS.get(preset, {}).get(key, owner.model_fields[key].default)
        out[key] = json.loads(json.dumps(value))  # tuples as lists, as model_dump(mode="json") writes them
    return out


class LossConfig(Strict):
    infonce: Literal["one_way", "symmetric", "joint"] = "one_way"  # [paper] one_way; [code] joint
    temperature: float = Field(0.07, gt=0)  # tau
    learnable_temperature: bool = False
    euc_weight: float = Field(1.0, ge=0)  # lambda
    hyp_weight: float = Field(2.0, ge=0)  # beta
    angle_weight: float = Field(0.0, ge=0)  # [code] RKD angle term (released config: 2.0, others 0)
    euc_relation: Literal["dot", "distance"] = "dot"  # [paper] dot product; [code] mean-normalised distance
    hyp_curvature: float = Field(0.1, gt=0)  # c of the Poincare ball
    relation_loss: Literal["mse", "smooth_l1"] = "mse"  # [paper] MSE; [code] smooth-L1
    # infonce: InfoNCE + the relation terms above (SaliencyI2PLoc, SCNN-Contrast); triplet: AE-Spherical's
    # 4 triplet terms + pair distance on (query, positive, negatives) tuples; clip_soft: LIP-Loc's
    # soft-target CLIP loss at `temperature` (1.0 as published). The triplet_* fields are read by
    # triplet only (the radii by the tuple sampler too).
    kind: Literal["infonce", "triplet", "clip_soft"] = "infonce"
    triplet_margin: float = Field(0.31622776601683794, gt=0)  # sqrt(0.1)
    triplet_negatives: int = Field(5, ge=1)
    triplet_positive_radius: float = Field(20.0, gt=0)  # metres: one positive within
    triplet_negative_radius: float = Field(40.0, gt=0)  # metres: the negatives beyond
    # Tuples per epoch: None = one per eligible query (as published); N = a random N of them, drawn
    # afresh each epoch as a function of (seed, epoch): a tuple costs 7 frames, so at CPU scale an
    # epoch of every query costs 7x an InfoNCE epoch.
    triplet_anchors: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _check(self) -> LossConfig:
        if self.triplet_positive_radius > self.triplet_negative_radius:
            raise ValueError(f"triplet_positive_radius={self.triplet_positive_radius} exceeds "
                             f"triplet_negative_radius={self.triplet_negative_radius}")
        return self


# LossConfig fields that only the loss switch and the baselines' losses read (I2PLoss takes the others).
BASELINE_LOSS_FIELDS = ("kind", "triplet_margin", "triplet_negatives", "triplet_positive_radius",
                        "triplet_negative_radius", "triplet_anchors")


# Model sizes per preset; training / data defaults per preset live in orchestrator.config.
MODEL_PRESETS: dict[str, dict] = {
    # The paper's sizes: 512x1024 panorama, ViT-S/16 with the last 4 blocks trainable,
    # 3072 x 32 point groups, 12 x 384 point transformer, K = 64, 256-d descriptors.
    "paper": {},
    # A few minutes per run on a workstation CPU: same structure, fewer and narrower blocks.
    "small": {
        "image_size": (128, 256),
        "image_dim": 192,
        "image_depth": 4,
        "image_heads": 3,
        "image_trainable_blocks": 4,
        "point_tokens": 256,
        "group_size": 32,
        "pointnet_widths": (64, 128, 256, 512),
        "point_dim": 192,
        "point_depth": 4,
        "point_heads": 3,
        "clusters": 16,
        "descriptor_dim": 128,
        "ae_image_widths": (32, 64, 128, 256),
        "ae_point_widths": (32, 32, 32, 64, 512),
        "ae_stn_widths": (32, 64, 512, 256, 128),
        "lip_encoder": "resnet18",
        "cattaneo_vgg_widths": (16, 32, 64, 128, 128),
        "cattaneo_voxel_size": 1.5,
        "cattaneo_vfe_widths": (16, 64),
        "cattaneo_sparse_widths": (8, 16, 32),
        "cattaneo_aspp_dim": 128,
        "cattaneo_clusters": 16,
        "vxp_voxel_size": (0.8, 0.8, 0.4),
        "vxp_vfe_widths": (8, 32, 64),
        "vxp_sparse_widths": (8, 16, 32, 64, 128),
    },
    # Seconds per epoch on 2 CPU cores: tests and the demo.
    "tiny": {
        "image_size": (64, 128),
        "patch_size": 8,
        "image_dim": 64,
        "image_depth": 2,
        "image_heads": 2,
        "image_trainable_blocks": 2,
        "point_tokens": 64,
        "group_size": 16,
        "pointnet_widths": (32, 64, 128, 256),
        "point_dim": 64,
        "point_depth": 2,
        "point_heads": 2,
        "clusters": 8,
        "descriptor_dim": 64,
        "ae_image_widths": (8, 16, 32, 64),
        "ae_point_widths": (16, 16, 16, 32, 128),
        "ae_stn_widths": (16, 32, 128, 64, 32),
        "lip_encoder": "resnet18",
        # the voxel families at tiny: 1.5 m cubes for Cattaneo (33^3 cells, its front view 17 x 17 x 1),
        # 4 x 4 x 2 m for VXP (11^3 cells, 3^3 at its output)
        "cattaneo_vgg_widths": (8, 16, 32, 64, 64),
        "cattaneo_voxel_size": 1.5,
        "cattaneo_vfe_widths": (8, 32),
        "cattaneo_sparse_widths": (8, 16, 16),
        "cattaneo_aspp_dim": 32,
        "cattaneo_clusters": 8,
        "vxp_voxel_size": (4.0, 4.0, 2.0),
        "vxp_vfe_widths": (8, 16, 32),
        "vxp_sparse_widths": (8, 8, 16, 16, 32),
    },
}

LOSS_PRESETS: dict[str, dict] = {"paper": {}, "small": {}, "tiny": {}}
