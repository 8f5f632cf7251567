from __future__ import annotations

import logging
from pathlib import Path

import pytest
import timm
import torch
import torch.nn.functional as F

from models.config import ModelConfig
from models.image_tower import CheckpointError, ImageTower
from models.transformer import block_with_attention
from orchestrator.weights import build_model, read_checkpoint

TINY = dict(image_size=(32, 64), patch_size=8, dim=32, depth=3, heads=2, mlp_ratio=2.0, pool_grid=None,
            scores="none", score_heads="mean", score_weighting="normalized", aggregate_cls=False, token_l2=False,
            clusters=4, out_dim=16, aggregator="loupe")
# Paper-sized image tower, tiny point tower: what the pretrained tests need, and fast to build.
PAPER_IMAGE_TINY_POINTS = dict(
    point_tokens=16, group_size=8, pointnet_widths=(8, 16, 32, 64), point_dim=32, point_depth=1, point_heads=2,
    clusters=4, descriptor_dim=16,
)


def _tower(**kw) -> ImageTower:
    torch.manual_seed(0)
    return ImageTower(**{**TINY, "tokenizer": "patch", "trainable_blocks": 1, **kw})


# With a class token the last block's scores are its CLS row, computed beside SDPA; the [code]
# proxy does not reuse the forward's attention: every block stays fused either way.
@pytest.mark.parametrize(("scores", "fused_calls"), [("none", 3), ("attention", 3), ("code_proxy", 3)])
def test_sdpa_in_every_block_of_the_image_tower(
    monkeypatch: pytest.MonkeyPatch, scores: str, fused_calls: int
) -> None:
    calls = []
    real = F.scaled_dot_product_attention

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", counting)
    feats = _tower().forward_features(torch.randn(2, 3, 32, 64), scores=scores)
    assert len(calls) == fused_calls
    assert (feats.scores is None) == (scores == "none")


@pytest.mark.parametrize("has_cls", [True, False])
def test_explicit_attention_block_matches_the_fused_block(has_cls: bool) -> None:
    tower = _tower()
    block = tower.blocks[-1]
    x = torch.randn(2, 9, 32)
    out, scores = block_with_attention(block, x, has_cls=has_cls, detach=False)
    assert torch.allclose(out, block(x), atol=1e-5)
    assert scores.shape == (2, 2, 9)
    assert torch.allclose(scores.sum(-1), torch.ones(2, 2), atol=1e-5)
    assert scores.requires_grad
    _, detached = block_with_attention(block, x, has_cls=has_cls, detach=True)
    assert not detached.requires_grad and torch.allclose(detached, scores)


def test_layout_cls_pos_embed_and_norm_eps() -> None:
    tower = _tower()
    assert tower.pos_embed.shape == (1, 4 * 8 + 1, 32) and tower.cls_token.shape == (1, 1, 32)
    assert tower.norm.eps == 1e-6 and tower.blocks[0].norm1.eps == 1e-6
    assert tower.blocks[0].attn.qkv.bias is not None
    feats = tower.forward_features(torch.randn(2, 3, 32, 64))
    assert feats.tokens.shape == (2, 33, 32) and feats.has_cls and feats.grid == (4, 8)


@pytest.mark.parametrize("trainable", [0, 1, 3])
def test_freezing_keeps_the_last_blocks_and_the_embeddings_trainable(trainable: int) -> None:
    tower = _tower(trainable_blocks=trainable)
    for i, block in enumerate(tower.blocks):
        assert all(p.requires_grad == (i >= 3 - trainable) for p in block.parameters())
    for p in [tower.cls_token, tower.pos_embed, *tower.patch_embed.parameters(), *tower.norm.parameters()]:
        assert p.requires_grad
    tower.forward_features(torch.randn(2, 3, 32, 64)).tokens.square().sum().backward()
    for name, p in tower.named_parameters():
        if name.startswith("head."):
            continue  # the aggregator is not in this graph
        # Gradients still flow through frozen blocks to the patch embedding.
        assert (p.grad is not None) == p.requires_grad, name
        if p.requires_grad:
            assert p.grad.abs().sum() > 0, name


# --- pretrained timm checkpoints ---------------------------------------------------------


@pytest.fixture(scope="module")
def vit_s16(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, torch.Tensor]]:
    torch.manual_seed(1)
    vit = timm.create_model("vit_small_patch16_224", pretrained=False)
    state = vit.state_dict()
    path = tmp_path_factory.mktemp("ckpt") / "vit_s16.pth"
    torch.save(state, path)
    return path, state


def _paper_image_cfg(path: Path | None, **kw) -> ModelConfig:
    return ModelConfig(**PAPER_IMAGE_TINY_POINTS, pretrained=str(path) if path else None, **kw)


def test_pretrained_vit_s16_loads_into_the_panorama_model(vit_s16, caplog: pytest.LogCaptureFixture) -> None:
    path, state = vit_s16
    with caplog.at_level(logging.INFO, logger="models.image_tower"):
        model = build_model(_paper_image_cfg(path))
    tower = model.image_tower
    assert "head.weight" in caplog.text and "head.bias" in caplog.text  # dropped keys are named
    for key in ("blocks.0.attn.qkv.weight", "blocks.11.mlp.fc2.bias", "patch_embed.proj.weight", "cls_token",
                "norm.weight"):
        assert torch.equal(tower.state_dict()[key], state[key]), key
    pos = tower.pos_embed.detach()
    assert pos.shape == (1, 1 + 32 * 64, 384)
    assert torch.equal(pos[:, 0], state["pos_embed"][:, 0])  # CLS position kept
    grid = state["pos_embed"][:, 1:].reshape(1, 14, 14, 384).permute(0, 3, 1, 2)
    expected = F.interpolate(grid, size=(32, 64), mode="bicubic", antialias=True)
    assert torch.allclose(pos[:, 1:], expected.permute(0, 2, 3, 1).reshape(1, -1, 384), atol=1e-6)
    # Freezing still applies after loading.
    assert not any(p.requires_grad for p in tower.blocks[7].parameters())
    assert all(p.requires_grad for p in tower.blocks[8].parameters())


def test_pretrained_into_spherical_tokenizer_drops_patch_embed(vit_s16, caplog: pytest.LogCaptureFixture) -> None:
    path, state = vit_s16
    with caplog.at_level(logging.INFO, logger="models.image_tower"):
        model = build_model(_paper_image_cfg(path, image_tokenizer="spherical", spherical_pool_grid=(14, 14)))
    assert "patch_embed.proj.weight" in caplog.text and "stem." in caplog.text
    # 14 x 14 grid: the table fits as it is.
    assert torch.equal(model.image_tower.pos_embed.detach(), state["pos_embed"])


def test_checkpoint_wrapped_under_model_key_is_accepted(vit_s16, tmp_path: Path) -> None:
    path, state = vit_s16
    wrapped = tmp_path / "wrapped.pt"
    torch.save({"model": state, "epoch": 3}, wrapped)
    assert set(read_checkpoint(wrapped)) == set(state)


def test_a_random_dict_is_a_clear_error_naming_keys(tmp_path: Path) -> None:
    bad = tmp_path / "random.pt"
    torch.save({"foo.weight": torch.zeros(3), "bar": torch.ones(2)}, bad)
    with pytest.raises(CheckpointError) as err:
        build_model(_paper_image_cfg(bad))
    msg = str(err.value)
    assert "\n" not in msg and str(bad) in msg
    assert "missing keys" in msg and "cls_token" in msg
    assert "unexpected keys" in msg and "foo.weight" in msg


def test_wrong_shapes_are_named(vit_s16, tmp_path: Path) -> None:
    _, state = vit_s16
    broken = dict(state)
    broken["blocks.3.mlp.fc1.weight"] = torch.zeros(10, 384)
    path = tmp_path / "broken.pt"
    torch.save(broken, path)
    with pytest.raises(CheckpointError, match=r"blocks\.3\.mlp\.fc1\.weight \(10, 384\)"):
        build_model(_paper_image_cfg(path))


@pytest.mark.parametrize("content", [b"not a checkpoint at all", None])
def test_missing_or_unreadable_file(tmp_path: Path, content: bytes | None) -> None:
    path = tmp_path / "weights.pt"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(CheckpointError, match="not found" if content is None else "not a torch checkpoint") as err:
        build_model(_paper_image_cfg(path))
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_non_tensor_entries_are_rejected(tmp_path: Path) -> None:
    path = tmp_path / "mixed.pt"
    torch.save({"cls_token": torch.zeros(1, 1, 384), "note": "hello"}, path)
    with pytest.raises(CheckpointError, match="not tensors: note"):
        read_checkpoint(path)
