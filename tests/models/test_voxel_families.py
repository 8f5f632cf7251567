"""KITTI Tab. 3's voxel families (METHOD.md section 9): counts at the paper preset, shapes at the small
presets, the teachers' strict loading of the published layouts (torchvision VGG16, timm ViT-S/8)."""

from __future__ import annotations

import pytest
import timm
import torch
import torchvision

from models.config import preset_model
from models.i2ploc import build_model, model_summary
from models.image_tower import CheckpointError

# METHOD.md section 9, derived from the layer definitions (BN running statistics excluded)
PAPER_COUNTS = {
    "cattaneo": {"image": 14_846_017, "point": 11_196_864},
    "vxp": {"image": 21_768_833, "point": 5_891_457},
}


@pytest.mark.parametrize("family", ["cattaneo", "vxp"])
def test_paper_preset_parameter_counts_are_method_mds(family: str) -> None:
    summary = model_summary(build_model(preset_model("paper", family, group_size=1)))
    for tower, expected in PAPER_COUNTS[family].items():
        assert summary["towers"][tower]["trainable"] == expected, tower
    if family == "vxp":  # the student without its GeM + Linear head
        assert summary["modules"]["point_encoder"]["total"] == 5_792_896
        assert summary["image_grid"] == [28, 28]
    else:
        assert summary["image_grid"] == [15, 45]  # 240 x 720 at stride 16


def _cloud(b: int, n: int, *, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, n, 3, generator=g) * torch.tensor([40.0, 40.0, 8.0]) - torch.tensor([0.0, 20.0, 2.0])


@pytest.mark.parametrize("family", ["cattaneo", "vxp"])
@pytest.mark.slow  # ~5-15 s under load: the tiny VGG + sparse net forward and backward
def test_tiny_shapes_gradients_and_interface(family: str) -> None:
    cfg = preset_model("tiny", family, group_size=1)
    torch.manual_seed(0)
    model = build_model(cfg)
    image = torch.randn(2, 3, *cfg.image_size)
    pts = _cloud(2, cfg.point_tokens)
    img, pc = model(image, pts.unsqueeze(2), pts)
    assert img.descriptor.shape == pc.descriptor.shape == (2, cfg.descriptor_dim)
    feats = model.point_tower.forward_features(pts.unsqueeze(2), pts)
    assert feats.tokens.shape[0] == 2 and feats.tokens.shape[2] == (
        cfg.image_dim if family == "vxp" else cfg.cattaneo_aspp_dim)
    (img.descriptor.square().sum() + pc.descriptor.square().sum()).backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    # VXP's teacher keeps the ViT's final LayerNorm (counted in METHOD.md) but reads the tokens before it
    assert no_grad == (["image_tower.vit.norm.weight", "image_tower.vit.norm.bias"] if family == "vxp" else [])
    assert set(model.parameter_groups()) == {"image", "point", "aggregator"}


def test_vxp_student_features_know_their_image_cells() -> None:
    cfg = preset_model("tiny", "vxp", group_size=1)
    model = build_model(cfg).eval()
    # a single point straight ahead at 10 m lands in the middle of the token grid, in front
    pts = torch.tensor([[[10.0, 0.0, 0.0]]]).expand(1, cfg.point_tokens, 3).contiguous()
    feats = model.point_tower.forward_features(pts.unsqueeze(2), pts)
    assert feats.mask.sum() >= 1
    rows = feats.mask[0]
    assert bool(feats.in_image[0][rows].any())
    h, w = model.image_tower.grid_size
    cells = feats.cells[0][rows & feats.in_image[0]]
    assert ((cells[:, 0] >= 0) & (cells[:, 0] < h) & (cells[:, 1] >= 0) & (cells[:, 1] < w)).all()
    assert (feats.depth[0][rows] > 0).all()


def test_cattaneo_teacher_loads_torchvision_vgg16_strictly_and_names_the_classifier() -> None:
    paper = build_model(preset_model("paper", "cattaneo", group_size=1))
    with torch.device("meta"):
        tv = torchvision.models.vgg16()
    ours = {f"features.{k}": tuple(v.shape) for k, v in paper.image_tower.features.state_dict().items()}
    theirs = {k: tuple(v.shape) for k, v in tv.state_dict().items() if k.startswith("features.")}
    assert ours == theirs  # the same names and shapes: conv1_1 .. conv5_3
    tiny = build_model(preset_model("tiny", "cattaneo", group_size=1))
    state = {f"features.{k}": torch.randn_like(v) for k, v in tiny.image_tower.features.state_dict().items()}
    state["classifier.0.weight"] = torch.zeros(4, 4)
    report = tiny.image_tower.load_pretrained(state, source="vgg.pt")
    assert report["dropped"] == ["classifier.0.weight"]
    torch.testing.assert_close(tiny.image_tower.features[0].weight, state["features.0.weight"])
    with pytest.raises(CheckpointError, match="1 missing keys features.28.bias"):
        tiny.image_tower.load_pretrained({k: v for k, v in state.items() if k != "features.28.bias"}, source="vgg.pt")
    with pytest.raises(CheckpointError, match="wrong shapes: features.0.weight"):
        tiny.image_tower.load_pretrained({**state, "features.0.weight": torch.zeros(1, 3, 3, 3)}, source="vgg.pt")


def test_vxp_teacher_loads_timm_vit_s8_strictly_and_names_the_head() -> None:
    paper = build_model(preset_model("paper", "vxp", group_size=1))
    with torch.device("meta"):
        ref = timm.create_model("vit_small_patch8_224", pretrained=False)
    theirs = {k: tuple(v.shape) for k, v in ref.state_dict().items()}
    ours = {k: tuple(v.shape) for k, v in paper.image_tower.vit.state_dict().items()}
    assert ours == theirs  # DINO's ViT-S/8 as timm builds it (no classifier): the same names and shapes
    tiny = build_model(preset_model("tiny", "vxp", group_size=1))
    state = {k: torch.randn_like(v) for k, v in tiny.image_tower.vit.state_dict().items()}
    report = tiny.image_tower.load_pretrained({**state, "head.weight": torch.zeros(3, 64)}, source="dino.pt")
    assert report["dropped"] == ["head.weight"]
    torch.testing.assert_close(tiny.image_tower.vit.pos_embed, state["pos_embed"])
    with pytest.raises(CheckpointError, match="unexpected keys extra"):
        tiny.image_tower.load_pretrained({**state, "extra": torch.zeros(1)}, source="dino.pt")


def test_voxel_family_keys_are_checked() -> None:
    with pytest.raises(ValueError, match="leaves no front view"):
        preset_model("tiny", "cattaneo", cattaneo_voxel_size=3.0)
    with pytest.raises(ValueError, match="upper bound above"):
        preset_model("tiny", "vxp", vxp_range=(0.0, 0.0, 0.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="greater than or equal to 1"):
        preset_model("tiny", "vxp", vxp_sparse_widths=(8, 0, 8, 8, 8))
    with pytest.raises(ValueError, match="Extra inputs"):
        preset_model("tiny", "vxp", cattaneo_clusters=4)  # another family's key
