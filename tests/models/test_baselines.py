"""The paper's baselines as model families: AE-Spherical (SCNN-Contrast) and LIP-Loc, and their losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import timm
import torch
import torchvision

from models.ae_spherical import SphereResNet, ae_spherical_towers
from models.baseline_losses import AETripletLoss, ClipSoftLoss, ae_triplet_loss, clip_soft_loss, triplet_term
from models.config import LossConfig, preset_model
from models.i2ploc import SaliencyI2PLoc, build_model, model_summary
from models.image_tower import CheckpointError
from models.lip_loc import lip_loc_towers
from models.losses import I2PLoss, build_loss, infonce
from models.netvlad import SEAttention
from models.pointnetvlad import STN, PointNetFeatures
from models.range_image import lidar_input
from orchestrator import weights
from orchestrator.config import resolve_config
from orchestrator.train.loop import train_items

TINY_AE = dict(image_size=(64, 128), image_widths=(8, 16, 32, 64), point_widths=(16, 16, 16, 32, 128),
               stn_widths=(16, 32, 128, 64, 32), clusters=8, out_dim=32)
PAPER_AE = dict(image_size=(512, 1024), image_widths=(64, 128, 256, 512), point_widths=(64, 64, 64, 128, 1024),
                stn_widths=(64, 128, 1024, 512, 256), clusters=64, out_dim=256)
TINY_LIP = dict(image_size=(32, 64), patch_size=8, dim=32, depth=1, heads=2, mlp_ratio=2.0, out_dim=32)


def _trainable(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def _ae(**kw) -> SaliencyI2PLoc:
    torch.manual_seed(0)
    image, point = ae_spherical_towers(**{**TINY_AE, **kw})
    return SaliencyI2PLoc(image_tower=image, point_tower=point, point_tokens=128, group_size=1)


def _lip(encoder: str = "vit", **kw) -> SaliencyI2PLoc:
    torch.manual_seed(0)
    image, point = lip_loc_towers(encoder=encoder, **{**TINY_LIP, **kw})
    return SaliencyI2PLoc(image_tower=image, point_tower=point, point_tokens=512, group_size=1)


def _clouds(b: int, n: int, *, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(b, n, 3, generator=g) * torch.tensor([15.0, 15.0, 1.0])
    return pts + torch.tensor([0.0, 0.0, -1.0])


# ----------------------------------------------------------------------------- AE-Spherical


def test_ae_spherical_paper_sizes_match_the_published_parameter_counts() -> None:
    image, point = ae_spherical_towers(**PAPER_AE)
    # [paper Tab. 6] image 19.763 M, point 20.041 M trainable.
    n_image, n_point = _trainable(image), _trainable(point)
    assert abs(n_image - 19.763e6) / 19.763e6 < 0.01
    assert abs(n_point - 20.041e6) / 20.041e6 < 0.01
    # by hand: torchvision ResNet-18 without fc 11,176,512 + SE 2 * 512 * 64 + NetVLAD 64 * 512 (+64) * 2
    # + 32,768 * 256 (+256)
    assert n_image == 11_176_512 + 65_536 + 32_768 + 64 + 32_768 + 8_388_608 + 256
    assert image.backbone.grid_size == (16, 32) and image.backbone.out_channels == 512
    assert n_point == 20_041_289
    assert all(p.requires_grad for p in image.parameters())  # all layers trainable


def test_sphere_resnet_has_resnet18_layout_and_kernels_of_torchvision() -> None:
    net = SphereResNet(image_size=(64, 128))
    ref = torchvision.models.resnet18()
    ours = {k.replace(".conv.weight", ".weight"): tuple(v.shape) for k, v in net.state_dict().items()}
    theirs = {k: tuple(v.shape) for k, v in ref.state_dict().items() if not k.startswith("fc.")}
    assert ours == theirs


def test_ae_spherical_tiny_shapes_and_unit_descriptors() -> None:
    model = _ae().eval()
    pts = _clouds(2, 128)
    with torch.no_grad():
        img, pc = model(torch.randn(2, 3, 64, 128), torch.zeros(2, 128, 1, 3), pts)
    assert img.descriptor.shape == (2, 32) and pc.descriptor.shape == (2, 32)
    assert img.grid == (2, 4) and img.tokens.shape == (2, 8, 64) and img.assignment.shape == (2, 8, 8)
    assert pc.tokens.shape == (2, 128, 128) and pc.assignment.shape == (2, 128, 8)
    torch.testing.assert_close(img.descriptor.norm(dim=-1), torch.ones(2))
    assert img.saliency is None and pc.saliency is None


def test_sphere_resnet_is_equivariant_to_a_yaw_of_one_output_column() -> None:
    # Spherical convs wrap in longitude: rolling the panorama by the total stride (32 px) rolls
    # the feature map by exactly one column.
    net = SphereResNet(image_size=(64, 128), widths=(8, 16, 32, 64)).eval()
    x = torch.randn(1, 3, 64, 128, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        a = net(x)
        b = net(torch.roll(x, shifts=32, dims=-1))
    torch.testing.assert_close(torch.roll(a, shifts=1, dims=-1), b, atol=1e-4, rtol=1e-4)


def test_se_gate_starts_uniform_and_scales_channels() -> None:
    se = SEAttention(channels=16, reduction=8)
    assert se.squeeze.bias is None and se.excite.bias is None
    assert se.squeeze.weight.std() < 0.01
    x = torch.randn(2, 16, 5)
    torch.testing.assert_close(se(x), x * 0.5, atol=1e-3, rtol=1e-3)


def test_pointnetvlad_starts_at_identity_stns_and_is_permutation_invariant() -> None:
    stn = STN(k=3, widths=(8, 8, 16, 8, 8))
    torch.testing.assert_close(stn(torch.randn(2, 3, 10)), torch.eye(3).expand(2, 3, 3))
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in stn.modules())  # no BN in the STNs
    model = _ae().eval()
    pts = _clouds(1, 128, seed=4)
    perm = torch.randperm(128, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        a = model.encode_points(torch.zeros(1, 128, 1, 3), pts).descriptor
        b = model.encode_points(torch.zeros(1, 128, 1, 3), pts[:, perm]).descriptor
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    feats = PointNetFeatures(widths=(8, 8, 8, 16, 32), stn_widths=(8, 8, 16, 8, 8))
    assert feats(pts).shape == (1, 128, 32)


def test_sphere_resnet_loads_a_torchvision_state_dict_strictly() -> None:
    image, _ = ae_spherical_towers(**TINY_AE)
    src = SphereResNet(image_size=(64, 128), widths=(8, 16, 32, 64))
    state = {k.replace(".conv.weight", ".weight"): torch.randn_like(v) if v.is_floating_point() else v
             for k, v in src.state_dict().items()}
    state["fc.weight"], state["fc.bias"] = torch.zeros(10, 64), torch.zeros(10)
    report = image.load_pretrained(state, source="rn18.pt")
    assert report["dropped"] == ["fc.bias", "fc.weight"]
    torch.testing.assert_close(image.backbone.layer4[1].conv2.conv.weight, state["layer4.1.conv2.weight"])
    del state["layer1.0.bn1.weight"]
    with pytest.raises(CheckpointError, match="1 missing keys"):
        image.load_pretrained(state, source="rn18.pt")


# ----------------------------------------------------------------------------- LIP-Loc


def test_lip_loc_resnet50_counts_and_shapes() -> None:
    model = _lip("resnet50", image_size=(64, 64)).eval()
    ref = timm.create_model("resnet50", pretrained=False, num_classes=0)
    assert _trainable(model.image_tower.backbone) == _trainable(ref)  # timm's ResNet-50 without fc
    # head: Linear 2048->32, Linear 32->32, LayerNorm(32)
    assert _trainable(model.image_tower.head) == 2048 * 32 + 32 + 32 * 32 + 32 + 64
    assert model.image_tower.backbone is not model.point_tower.backbone  # two separate encoders
    with torch.no_grad():
        img, pc = model(torch.randn(2, 3, 64, 64), torch.zeros(2, 512, 1, 3), _clouds(2, 512))
    assert img.descriptor.shape == (2, 32) and pc.descriptor.shape == (2, 32)
    assert img.grid == (2, 2) and img.tokens.shape == (2, 4, 2048)
    assert pc.assignment.shape == (2, 512, 1)  # one pseudo-cluster per input point


def test_lip_loc_vit_paper_size_is_vit_s16_with_a_384_to_2048_linear() -> None:
    image, _ = lip_loc_towers(encoder="vit", image_size=(224, 224), patch_size=16, dim=384, depth=12, heads=6,
                              mlp_ratio=4.0, out_dim=256)
    ref = timm.create_model("vit_small_patch16_224", pretrained=False, num_classes=0)
    assert _trainable(image.backbone) == _trainable(ref)
    assert _trainable(image.head) == (384 * 2048 + 2048) + (2048 * 256 + 256) + (256 * 256 + 256) + 512
    assert all(p.requires_grad for p in image.parameters())


def test_lip_loc_vit_tiny_shapes_and_lidar_side_sees_the_range_image() -> None:
    model = _lip().eval()
    pts = _clouds(2, 512)
    with torch.no_grad():
        img, pc = model(torch.randn(2, 3, 32, 64), torch.zeros(2, 512, 1, 3), pts)
        far = model.encode_points(torch.zeros(2, 512, 1, 3), pts * 100)  # everything beyond 50 m: empty image
        empty = model.point_tower.head.project(
            model.point_tower._encode(lidar_input(torch.zeros(2, 0, 3), size=(32, 64))).tokens[:, 0])
    assert img.descriptor.shape == (2, 32) and img.grid == (4, 8) and img.tokens.shape == (2, 32, 32)
    torch.testing.assert_close(far.descriptor, empty)
    assert (pc.descriptor - far.descriptor).abs().max() > 1e-3


def test_lip_loc_warns_on_a_panorama(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("WARNING", logger="models.lip_loc"):
        lip_loc_towers(encoder="vit", **{**TINY_LIP, "image_size": (32, 64)})
    assert "perspective-camera method" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="models.lip_loc"):
        lip_loc_towers(encoder="vit", **{**TINY_LIP, "image_size": (32, 32)})
    assert "perspective-camera" not in caplog.text


def test_lip_loc_pretrained_loads_both_encoders_and_names_dropped_keys() -> None:
    model = _lip("resnet50", image_size=(64, 64))
    state = timm.create_model("resnet50", pretrained=False).state_dict()  # with its fc classifier
    for tower in (model.image_tower, model.point_tower):
        assert tower.load_pretrained(state, source="r50.pt")["dropped"] == ["fc.bias", "fc.weight"]
        torch.testing.assert_close(tower.backbone.conv1.weight, state["conv1.weight"])
    with pytest.raises(CheckpointError, match="does not fit timm's resnet50"):
        model.image_tower.load_pretrained({**state, "extra.weight": torch.zeros(1)}, source="r50.pt")
    vit = _lip("vit")
    ref = timm.create_model("vit_small_patch16_224", pretrained=False, embed_dim=32, depth=1, num_heads=2,
                            mlp_ratio=2.0, patch_size=8, img_size=(32, 32))  # square, as timm's are
    report = vit.image_tower.load_pretrained(ref.state_dict(), source="vit.pt")
    assert report["dropped"] == ["head.bias", "head.weight"]
    torch.testing.assert_close(vit.image_tower.backbone.blocks[0].attn.qkv.weight, ref.blocks[0].attn.qkv.weight)
    assert vit.image_tower.backbone.pos_embed.shape == (1, 1 + 4 * 8, 32)  # 4 x 4 table resampled to 4 x 8


# ----------------------------------------------------------------------------- losses


def test_triplet_term_sums_over_negatives_and_averages_over_the_batch() -> None:
    m = math.sqrt(0.1)
    anchor = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    positive = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    negatives = torch.tensor([[[0.5, 0.0], [2.0, 0.0], [1.0, 0.0]],  # hinge 0.5 + m, 0, m
                              [[3.0, 0.0], [0.0, 4.0], [0.0, 5.0]]])  # all beyond the margin: 0
    value = triplet_term(anchor=anchor, positive=positive, negatives=negatives, margin=m)
    assert value.item() == pytest.approx(((0.5 + m) + m) / 2, abs=1e-6)


def test_ae_triplet_loss_on_hand_computed_values() -> None:
    m = math.sqrt(0.1)
    img = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]]])  # query, positive, one negative
    pc = torch.tensor([[[0.0, 1.0], [1.0, 1.0], [0.0, 0.5]]])
    out = ae_triplet_loss(img=img, pc=pc, margin=m)
    assert out["pair"].item() == pytest.approx(1.0, abs=1e-6)
    assert out["img_img"].item() == pytest.approx(0.0, abs=1e-6)  # 1 - 3 + m < 0
    assert out["img_pc"].item() == pytest.approx(math.sqrt(2) - 0.5 + m, abs=1e-6)
    assert out["pc_img"].item() == pytest.approx(0.0, abs=1e-6)  # sqrt 2 - sqrt 10 + m < 0
    assert out["pc_pc"].item() == pytest.approx(1 - 0.5 + m, abs=1e-6)
    expected = 1.0 + (math.sqrt(2) - 0.5 + m) + 0.1 * (0.5 + m)
    assert out["total"].item() == pytest.approx(expected, abs=1e-6)
    flat = AETripletLoss(negatives=1)(img.reshape(3, 2), pc.reshape(3, 2))
    assert flat["total"].item() == pytest.approx(expected, abs=1e-6)
    with pytest.raises(ValueError, match="B \\* 7"):
        AETripletLoss(negatives=5)(img.reshape(3, 2), pc.reshape(3, 2))


def test_clip_soft_loss_on_hand_computed_values() -> None:
    cam = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    lidar = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    # logits L C^T = [[1, 0], [1, 0]]; targets softmax(([[1, 0], [0, 1]] + [[1, 1], [1, 1]]) / 2)
    t0 = math.exp(1.0) / (math.exp(1.0) + math.exp(0.5))  # softmax([1, 0.5])[0]
    lse = math.log(math.exp(1.0) + 1.0)  # log-sum-exp of the logit row [1, 0]
    lidar_rows = [t0 * (lse - 1) + (1 - t0) * lse, (1 - t0) * (lse - 1) + t0 * lse]
    image_rows = [math.log(2.0), math.log(2.0)]  # logits^T rows [1, 1] and [0, 0] are uniform
    out = clip_soft_loss(img=cam, pc=lidar, temperature=1.0)
    assert out["lidar"].item() == pytest.approx(sum(lidar_rows) / 2, abs=1e-6)
    assert out["image"].item() == pytest.approx(sum(image_rows) / 2, abs=1e-6)
    assert out["total"].item() == pytest.approx((sum(lidar_rows) + sum(image_rows)) / 4, abs=1e-6)
    assert ClipSoftLoss(temperature=1.0)(cam, lidar)["total"].item() == pytest.approx(out["total"].item())


# ----------------------------------------------------------------------------- a tiny training per family


def _fit(model: SaliencyI2PLoc, loss_fn, image: torch.Tensor, points: torch.Tensor, *, steps: int) -> list[float]:
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    neigh = torch.zeros(points.shape[0], points.shape[1], 1, 3)
    losses = []
    for _ in range(steps):
        img, pc = model(image, neigh, points)
        loss = loss_fn(img.descriptor, pc.descriptor)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def test_ae_spherical_trains_with_the_triplet_loss() -> None:
    model = _ae().train()
    g = torch.Generator().manual_seed(0)
    image, points = torch.randn(2 * 3, 3, 64, 128, generator=g), _clouds(2 * 3, 128, seed=1)
    losses = _fit(model, AETripletLoss(negatives=1), image, points, steps=8)
    assert losses[-1] < 0.8 * losses[0]


def test_scnn_contrast_is_ae_spherical_with_infonce() -> None:
    model = _ae().train()
    g = torch.Generator().manual_seed(0)
    image, points = torch.randn(4, 3, 64, 128, generator=g), _clouds(4, 128, seed=1)

    def loss_fn(img: torch.Tensor, pc: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"total": infonce(img=img, pc=pc, temperature=0.07, form="one_way")}

    losses = _fit(model, loss_fn, image, points, steps=8)
    assert losses[-1] < 0.8 * losses[0]


def test_lip_loc_trains_with_the_soft_clip_loss() -> None:
    # The CPU-sized ResNet-18 stand-in (a from-scratch tiny ViT starts with near-identical embeddings).
    model = _lip("resnet18", image_size=(16, 16)).train()
    points = _clouds(4, 512, seed=1)
    # a camera that sees what the LiDAR sees (its range image, plus noise): a learnable pairing
    image = lidar_input(points, size=(16, 16)) + 0.1 * torch.randn(4, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    losses = _fit(model, ClipSoftLoss(temperature=1.0), image, points, steps=5)
    assert losses[-1] < 0.7 * losses[0]


# ----------------------------------------------------------------------------- the config switches


def test_family_switch_builds_each_family_at_every_preset_with_its_interface() -> None:
    for preset in ("tiny", "small"):
        for family, extra in (("ae_spherical", {}), ("lip_loc", {"image_size": (64, 64)})):
            cfg = preset_model(preset, family, group_size=1, **extra)
            torch.manual_seed(0)
            model = build_model(cfg).eval()
            summary = model_summary(model)
            assert summary["descriptor_dim"] == cfg.descriptor_dim
            assert set(model.parameter_groups()) == {"image", "point", "aggregator"}
            pts = _clouds(2, cfg.point_tokens)
            with torch.no_grad():
                img, pc = model(torch.randn(2, 3, *cfg.image_size), torch.zeros(2, cfg.point_tokens, 1, 3), pts)
            assert img.descriptor.shape == pc.descriptor.shape == (2, cfg.descriptor_dim), (preset, family)


def test_paper_preset_parameter_counts_through_the_config() -> None:
    model = build_model(preset_model("paper", "ae_spherical"))
    towers = model_summary(model)["towers"]
    assert towers["image"]["trainable"] == 19_696_512  # 0.34 % below the published 19.763 M
    assert towers["point"]["trainable"] == 20_041_289  # the published 20.041 M


def test_ae_spherical_config_rejects_an_image_size_off_its_output_stride() -> None:
    with pytest.raises(ValueError, match="multiple of 32"):
        preset_model("tiny", "ae_spherical", image_size=(48, 96))


def test_pretrained_goes_to_the_family_encoders(tmp_path) -> None:
    path = tmp_path / "r18.pt"
    torch.save(timm.create_model("resnet18", pretrained=False).state_dict(), path)
    cfg = preset_model("tiny", "lip_loc", image_size=(32, 32), pretrained=str(path))
    model = weights.build_model(cfg)
    ref = torch.load(path, weights_only=True)["conv1.weight"]
    for tower in (model.image_tower, model.point_tower):
        torch.testing.assert_close(tower.backbone.conv1.weight, ref)
    # a ResNet-18 is not a SphereResNet of the tiny widths: strict loading names the problem
    with pytest.raises(CheckpointError, match="wrong shapes"):
        weights.build_model(preset_model("tiny", "ae_spherical", pretrained=str(path)))


def test_loss_kind_and_triplet_fields_switch_the_loss() -> None:
    g = torch.Generator().manual_seed(0)
    img, pc = torch.randn(14, 8, generator=g), torch.randn(14, 8, generator=g)
    assert isinstance(build_loss(LossConfig()), I2PLoss)
    assert isinstance(build_loss(LossConfig(kind="clip_soft")), ClipSoftLoss)
    a = build_loss(LossConfig(kind="triplet"))
    assert isinstance(a, AETripletLoss) and a.tuple_size == 7 and a.margin == pytest.approx(math.sqrt(0.1))
    assert build_loss(LossConfig(kind="triplet", triplet_negatives=1)).tuple_size == 3
    assert (a(img, pc)["total"] - build_loss(LossConfig(kind="triplet", triplet_margin=2.0))(img, pc)["total"]).abs() > 1e-3
    t1 = build_loss(LossConfig(kind="clip_soft", temperature=1.0))(img[:4], pc[:4])["total"]
    t2 = build_loss(LossConfig(kind="clip_soft", temperature=0.5))(img[:4], pc[:4])["total"]
    assert abs(t1.item() - t2.item()) > 1e-3
    with pytest.raises(ValueError, match="exceeds"):
        LossConfig(triplet_positive_radius=50.0)


def test_train_items_serves_tuples_only_for_the_triplet_loss() -> None:
    class Pairs(torch.utils.data.Dataset):
        positions = np.stack([np.arange(40) * 3.0, np.zeros(40)], axis=1)

        def __len__(self) -> int:
            return 40

    pairs = Pairs()
    assert train_items(pairs, cfg=resolve_config(preset="tiny")) is pairs  # the pair path is untouched
    cfg = resolve_config(preset="tiny", overrides={"loss.kind": "triplet", "loss.triplet_negatives": 3,
                                                   "loss.triplet_positive_radius": 6.0,
                                                   "loss.triplet_negative_radius": 30.0})
    tuples = train_items(pairs, cfg=cfg)
    t = tuples.triplets
    assert tuples.tuple_size == 5 and t.negatives.shape[1] == 3
    assert (np.abs(t.queries - t.positives) * 3.0 <= 6.0).all()
    assert (np.abs(t.queries[:, None] - t.negatives) * 3.0 > 30.0).all()
