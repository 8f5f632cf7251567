from __future__ import annotations

import functools
from typing import Any

import pytest
import timm
import torch

from models.config import MODEL_PRESETS, ModelConfig, ModelKeys, preset_model
from models.i2ploc import SaliencyI2PLoc, build_model, model_summary
from models.saliency import TowerOutput, saliency_weights
from models.transformer import code_proxy_scores
from orchestrator import weights
from orchestrator.data.grouping import group_batch

TINY = MODEL_PRESETS["tiny"]


def _tiny(**kw: Any) -> ModelConfig:
    return preset_model("tiny", kw.pop("family", "saliencyi2ploc"), **kw)


def _inputs(cfg: ModelConfig, model: SaliencyI2PLoc, *, batch: int = 2) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(7)
    image = torch.randn(batch, 3, *cfg.image_size, generator=g)
    points = torch.randn(batch, 256, 3, generator=g) * 10
    neigh, centers = group_batch(points.numpy(), num_groups=cfg.point_tokens, group_size=cfg.group_size)
    return image, torch.from_numpy(neigh), torch.from_numpy(centers)


def _step(model: SaliencyI2PLoc, cfg: ModelConfig, *, batch: int = 2) -> tuple[TowerOutput, TowerOutput]:
    img, pc = model(*_inputs(cfg, model, batch=batch))
    # Every output term feeds the loss so that each trainable parameter can receive a gradient.
    loss = (img.descriptor * pc.descriptor).sum() + img.tokens.square().mean() + pc.tokens.square().mean()
    loss.backward()
    return img, pc


def test_tiny_forward_backward_shapes_and_gradients() -> None:
    cfg = _tiny(image_trainable_blocks=1)
    torch.manual_seed(0)
    model = build_model(cfg)
    img, pc = _step(model, cfg, batch=3)
    assert img.descriptor.shape == pc.descriptor.shape == (3, cfg.descriptor_dim)
    for out in (img, pc):
        assert torch.allclose(out.descriptor.norm(dim=-1), torch.ones(3), atol=1e-5)
        assert out.saliency.shape == out.tokens.shape[:2]
        assert out.assignment.shape == (*out.tokens.shape[:2], cfg.clusters)
    assert img.tokens.shape == (3, 8 * 16, cfg.image_dim) and img.grid == (8, 16)
    assert pc.tokens.shape == (3, cfg.point_tokens, cfg.point_dim) and pc.grid is None
    for name, p in model.named_parameters():
        assert (p.grad is not None) == p.requires_grad, name
        if p.requires_grad:
            assert p.grad.abs().sum() > 0, f"{name} got a zero gradient"
    assert not any(p.requires_grad for p in model.image_tower.blocks[0].parameters())


def test_parameter_groups_partition_the_trainable_parameters() -> None:
    model = build_model(_tiny(image_trainable_blocks=1))
    groups = model.parameter_groups()
    assert set(groups) == {"image", "point", "aggregator"}
    ids = [id(p) for ps in groups.values() for p in ps]
    assert len(ids) == len(set(ids))
    assert set(ids) == {id(p) for p in model.parameters() if p.requires_grad}
    assert {id(p) for p in groups["aggregator"]} == {
        id(p) for m in (model.image_tower.head, model.point_tower.head) for p in m.parameters()
    }
    assert all(p.requires_grad for ps in groups.values() for p in ps)


def test_paper_preset_parameter_counts_match_the_paper() -> None:
    s = model_summary(build_model(ModelConfig(**MODEL_PRESETS["paper"])))
    paper = {  # [paper Tab. 6], trainable parameters, millions
        ("modules", "image_encoder"): 8.18,
        ("modules", "image_aggregator"): 6.41,
        ("modules", "point_encoder"): 22.55,
        ("modules", "point_aggregator"): 6.41,
        ("towers", "image"): 14.58,
        ("towers", "point"): 28.95,
    }
    for (section, key), millions in paper.items():
        got = s[section][key]["trainable"] / 1e6
        assert abs(got - millions) / millions < 0.01, (key, got, millions)
    assert abs(s["total"]["trainable"] / 1e6 - 43.54) / 43.54 < 0.01
    assert s["tokens"] == {"image": 2048, "point": 3072} and s["descriptor_dim"] == 256


def test_saliency_weights_rules() -> None:
    uniform = torch.full((2, 3, 10), 0.1)
    assert torch.allclose(saliency_weights(uniform, heads="mean", weighting="normalized"), torch.ones(2, 10))
    scores = torch.rand(2, 3, 10)
    norm = saliency_weights(scores, heads="mean", weighting="normalized")
    assert torch.allclose(norm.mean(-1), torch.ones(2))
    # The mean-1 normalisation removes the factor between a head sum and a head mean.
    assert torch.allclose(norm, saliency_weights(scores, heads="sum", weighting="normalized"))
    assert torch.allclose(saliency_weights(scores, heads="sum", weighting="sigmoid"), torch.sigmoid(scores.sum(1)))
    assert torch.allclose(saliency_weights(scores, heads="mean", weighting="sigmoid"), torch.sigmoid(scores.mean(1)))


@pytest.mark.parametrize("point_cls", [False, True])
def test_uniform_attention_reduces_to_plain_netvlad(point_cls: bool) -> None:
    cfg = _tiny(point_cls_token=point_cls)
    torch.manual_seed(0)
    model = build_model(cfg)
    for tower in (model.image_tower, model.point_tower):
        qkv = tower.blocks[-1].attn.qkv
        dim = qkv.in_features
        with torch.no_grad():  # q = k = 0: every attention row is uniform
            qkv.weight[: 2 * dim] = 0
            if qkv.bias is not None:
                qkv.bias[: 2 * dim] = 0
    plain = build_model(cfg.model_copy(update={"saliency": False}))
    plain.load_state_dict(model.state_dict())
    inputs = _inputs(cfg, model)
    (img, pc), (img0, pc0) = model(*inputs), plain(*inputs)
    assert img0.saliency is None and pc0.saliency is None
    for a, b in ((img, img0), (pc, pc0)):
        assert torch.allclose(a.saliency, torch.ones_like(a.saliency), atol=1e-5)
        assert torch.allclose(a.descriptor, b.descriptor, atol=1e-5)


def test_code_proxy_weights_carry_no_gradient() -> None:
    for source, grad in (("attention", True), ("code_proxy", False)):
        cfg = _tiny(saliency_source=source)
        model = build_model(cfg)
        img, pc = model(*_inputs(cfg, model))
        assert img.saliency.requires_grad is grad and pc.saliency.requires_grad is grad


def test_cls_in_the_aggregated_set() -> None:
    cfg = _tiny(aggregate_cls=True, point_cls_token=True)
    model = build_model(cfg)
    img, pc = model(*_inputs(cfg, model))
    assert img.tokens.shape[1] == 8 * 16 + 1 and pc.tokens.shape[1] == TINY["point_tokens"] + 1
    assert img.saliency.shape == img.tokens.shape[:2]


def test_input_shapes_are_checked() -> None:
    cfg = _tiny()
    model = build_model(cfg)
    image, neigh, centers = _inputs(cfg, model)
    with pytest.raises(ValueError, match="image must be"):
        model.encode_image(image[:, :, :32])
    with pytest.raises(ValueError, match="point_tokens=64"):
        model.encode_points(neigh[:, :10], centers[:, :10])


# --- no dead switch: every ModelConfig field changes the built model or what it computes ----


@pytest.fixture(scope="module")
def tiny_vit_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> str:
    # A real timm ViT with the tiny preset's widths (square 8 x 8 grid, resampled to 8 x 16 on load).
    torch.manual_seed(3)
    vit = timm.models.vision_transformer.VisionTransformer(
        img_size=64, patch_size=8, embed_dim=64, depth=2, num_heads=2, mlp_ratio=4.0, num_classes=5
    )
    path = tmp_path_factory.mktemp("tinyvit") / "tiny_vit.pth"
    torch.save(vit.state_dict(), path)
    return str(path)


_CAT = {"family": "cattaneo", "group_size": 1}
_VXP = {"family": "vxp", "group_size": 1}
# field -> (base overrides on the tiny preset, the changed value)
SWITCHES: dict[str, tuple[dict[str, Any], Any]] = {
    "image_size": ({}, (32, 64)),
    "image_tokenizer": ({}, "spherical"),
    "patch_size": ({}, 16),
    "image_dim": ({}, 32),
    "image_depth": ({}, 3),
    "image_heads": ({}, 4),
    "image_trainable_blocks": ({}, 1),
    "image_token_l2": ({}, True),
    "spherical_pool_grid": ({"image_tokenizer": "spherical"}, (4, 8)),
    "pretrained": ({}, "CHECKPOINT"),
    "point_tokens": ({}, 32),
    "group_size": ({}, 8),
    "pointnet_widths": ({}, (16, 32, 64, 128)),
    "point_tokenizer_l2": ({}, True),
    "point_dim": ({}, 32),
    "point_depth": ({}, 3),
    "point_heads": ({}, 4),
    "point_cls_token": ({}, True),
    "mlp_ratio": ({}, 2.0),
    # fp32 "auto" runs SDPA: the explicit form rounds differently (tests/models/test_transformer.py
    # checks the dispatch itself and the two kernels' float64 agreement).
    "attention": ({}, "math"),
    "saliency": ({}, False),
    "saliency_source": ({}, "code_proxy"),
    # Under the mean-1 weighting a head sum and a head mean give the same weights (see above).
    "saliency_heads": ({"saliency_weighting": "sigmoid"}, "sum"),
    "saliency_weighting": ({}, "sigmoid"),
    "aggregate_cls": ({}, True),
    "aggregator": ({}, "netvlad"),
    "clusters": ({}, 4),
    "descriptor_dim": ({}, 32),
    # the baselines' families (models/ae_spherical.py, models/lip_loc.py; tests/models/test_baselines.py)
    "family": ({}, "ae_spherical"),
    "ae_image_widths": ({"family": "ae_spherical"}, (8, 16, 32, 32)),
    "ae_point_widths": ({"family": "ae_spherical"}, (16, 16, 16, 32, 64)),
    "ae_stn_widths": ({"family": "ae_spherical"}, (16, 32, 64, 64, 32)),
    "lip_encoder": ({"family": "lip_loc", "image_size": (32, 32)}, "vit"),
    # KITTI Tab. 3's voxel families (models/cattaneo.py, models/vxp.py; tests/models/test_voxel_families.py)
    "cattaneo_vgg_widths": (_CAT, (8, 16, 32, 64, 32)),
    "cattaneo_voxel_size": (_CAT, 1.25),
    "cattaneo_range": (_CAT, (0.0, -20.0, -20.0, 50.0, 20.0, 20.0)),
    # coarse voxels and every point of the cloud: voxels hold several points, so a cap of 1 drops some
    "cattaneo_max_points": ({**_CAT, "point_tokens": 256}, 1),
    "cattaneo_max_voxels": (_CAT, 10),
    "cattaneo_vfe_widths": (_CAT, (8, 16)),
    "cattaneo_sparse_widths": (_CAT, (8, 8, 8)),
    "cattaneo_aspp_dim": (_CAT, 16),
    "cattaneo_clusters": (_CAT, 4),
    "vxp_voxel_size": (_VXP, (3.0, 3.0, 2.0)),
    "vxp_range": (_VXP, (0.0, -20.0, -4.0, 40.0, 20.0, 18.0)),
    "vxp_max_points": ({**_VXP, "point_tokens": 256}, 1),
    "vxp_max_voxels": (_VXP, 10),
    "vxp_vfe_widths": (_VXP, (8, 8, 16)),
    "vxp_sparse_widths": (_VXP, (8, 8, 8, 16, 16)),
    "vxp_intrinsics": (_VXP, (0.3, 0.6, 0.5, 0.4)),
}


def test_every_model_field_has_a_switch_case() -> None:
    assert set(SWITCHES) == set(ModelKeys.model_fields)  # every family's keys


@functools.lru_cache(maxsize=8)  # the base configs repeat across cases; outputs are only read
def _fingerprint(cfg: ModelConfig) -> dict[str, Any]:
    torch.manual_seed(0)
    model = weights.build_model(cfg)  # reads `pretrained` (the one case that sets it)
    img, pc = _step(model, cfg)
    outputs = {}
    for tower, out in (("img", img), ("pc", pc)):
        for name in ("descriptor", "tokens", "saliency", "assignment"):
            value = getattr(out, name)
            outputs[f"{tower}.{name}"] = None if value is None else value.detach()
    return {
        "params": {n: (tuple(p.shape), p.requires_grad, p.detach().clone()) for n, p in model.named_parameters()},
        "grads": {n: p.grad for n, p in model.named_parameters() if p.grad is not None},
        "outputs": outputs,
    }


def _tensors_differ(a: dict[str, Any], b: dict[str, Any]) -> bool:
    if a.keys() != b.keys():
        return True
    for key in a:
        x, y = a[key], b[key]
        if (x is None) != (y is None):
            return True
        if x is None:
            continue
        if isinstance(x, tuple):
            if x[:2] != y[:2] or not torch.equal(x[2], y[2]):
                return True
        elif x.shape != y.shape or not torch.allclose(x, y, atol=1e-6):
            return True
    return False


# the voxel families build and run slower (a sparse convolution per layer in Python): slow cases
@pytest.mark.parametrize("field", [pytest.param(f, marks=pytest.mark.slow) if f.startswith(("cattaneo_", "vxp_"))
                                   else f for f in SWITCHES])
def test_switch_changes_the_model(field: str, tiny_vit_checkpoint: str) -> None:
    base_kw, value = SWITCHES[field]
    if value == "CHECKPOINT":
        value = tiny_vit_checkpoint
    base, changed = _tiny(**base_kw), _tiny(**{**base_kw, field: value})
    assert getattr(base, field) != getattr(changed, field)
    fa, fb = _fingerprint(base), _fingerprint(changed)
    assert any(_tensors_differ(fa[k], fb[k]) for k in ("params", "outputs", "grads")), field


@pytest.mark.slow
def test_paper_preset_forward_at_batch_one() -> None:
    cfg = ModelConfig(**MODEL_PRESETS["paper"])
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    g = torch.Generator().manual_seed(0)
    image = torch.randn(1, 3, *cfg.image_size, generator=g)
    points = torch.randn(1, 20480, 3, generator=g) * 20
    neigh, centers = group_batch(points.numpy(), num_groups=cfg.point_tokens, group_size=cfg.group_size)
    with torch.no_grad():
        img, pc = model(image, torch.from_numpy(neigh), torch.from_numpy(centers))
    assert img.tokens.shape == (1, 2048, 384) and pc.tokens.shape == (1, 3072, 384)
    assert torch.allclose(img.descriptor.norm(dim=-1), torch.ones(1), atol=1e-5)
    assert torch.isfinite(pc.descriptor).all() and torch.isfinite(img.saliency).all()


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"image_tokenizer": "spherical", "image_size": (48, 96), "patch_size": 12}, "power of 2"),
        ({"spherical_pool_grid": (4, 4)}, "needs image_tokenizer='spherical'"),
        ({"image_tokenizer": "spherical", "spherical_pool_grid": (9, 4)}, "must fit in the token grid"),
    ],
)
def test_config_rejects_tokenizer_settings_the_model_cannot_build(kw: dict[str, Any], needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        _tiny(**kw)


def test_code_proxy_weights_come_from_the_output_tokens() -> None:
    # The released code's full rule: proxy scores, summed over heads, sigmoid weights.
    cfg = _tiny(saliency_source="code_proxy", saliency_heads="sum", saliency_weighting="sigmoid",
                point_cls_token=True)
    torch.manual_seed(0)
    model = build_model(cfg)
    image, neigh, centers = _inputs(cfg, model)
    img, pc = model(image, neigh, centers)
    for tower, out, feats in ((model.image_tower, img, model.image_tower.forward_features(image, scores="none")),
                              (model.point_tower, pc, model.point_tower.forward_features(neigh, centers, scores="none"))):
        proxy = code_proxy_scores(tower.blocks[-1], feats.tokens, has_cls=True)  # no positions re-added
        assert torch.allclose(out.saliency, torch.sigmoid(proxy.sum(dim=1)[:, 1:]), atol=1e-6)
        # Scores sum to the number of heads, so the weights sit just above sigmoid(0) = 0.5.
        assert (out.saliency > 0.5).all() and (out.saliency < 0.6).all()


def test_checkpoints_from_before_the_heads_moved_still_load() -> None:
    model = build_model(_tiny())
    old = {}
    for key, value in model.state_dict().items():
        for tower in ("image", "point"):
            key = key.replace(f"{tower}_tower.head.netvlad.", f"{tower}_aggregator.")
        old[key] = value + 1 if value.is_floating_point() else value
    fresh = build_model(_tiny())
    fresh.load_state_dict(old)  # strict
    assert torch.equal(fresh.point_tower.head.netvlad.centroids, model.point_tower.head.netvlad.centroids + 1)
