"""Image tower: a timm ViT over the panorama with a patch or spherical-CNN tokenizer, and its head.

The module layout (patch_embed, cls_token, pos_embed, blocks, norm) is timm's
`VisionTransformer`, so a timm ViT state dict loads key for key (`load_timm_state_dict`).
As in timm, `forward_features` gives the tokens (and the last block's saliency scores) and
`forward_head` the global descriptor (saliency-weighted NetVLAD, `models.saliency`).
Every block runs timm's attention on `F.scaled_dot_product_attention`, except a last block
asked for its attention scores.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from typing import Literal

import torch
from timm.layers import PatchEmbed, resample_abs_pos_embed, trunc_normal_
from torch import Tensor, nn

from models.saliency import SaliencyHead, TowerOutput
from models.spherical import SphericalStem
from models.transformer import (
    AttentionKernel,
    ScoreMode,
    TowerFeatures,
    code_proxy_scores,
    init_transformer_weights,
    make_block,
    run_blocks,
)

log = logging.getLogger(__name__)

class CheckpointError(ValueError):
    """A pretrained checkpoint that is missing, unreadable or does not fit the model (one line)."""



class ImageTower(nn.Module):
    def __init__(
        self,
        *,
        image_size: tuple[int, int],
        tokenizer: Literal["patch", "spherical"],
        patch_size: int,
        dim: int,
        depth: int,
        heads: int,
        mlp_ratio: float,
        trainable_blocks: int,
        pool_grid: tuple[int, int] | None,
        scores: ScoreMode,
        score_heads: Literal["mean", "sum"],
        score_weighting: Literal["normalized", "sigmoid"],
        aggregate_cls: bool,
        token_l2: bool,
        clusters: int,
        out_dim: int,
        aggregator: Literal["netvlad", "loupe"],
        attention: AttentionKernel = "auto",
    ) -> None:
        super().__init__()
        self.attention = attention
        if not 0 <= trainable_blocks <= depth:
            raise ValueError(f"trainable_blocks must be in [0, depth={depth}], got {trainable_blocks=}")
        self.tokenizer = tokenizer
        self.image_size = tuple(image_size)
        self.dim = dim
        self.scores = scores
        if tokenizer == "patch":
            if pool_grid is not None:
                raise ValueError("pool_grid applies to the spherical tokenizer only")
            self.patch_embed = PatchEmbed(img_size=image_size, patch_size=patch_size, in_chans=3, embed_dim=dim)
            self.grid_size: tuple[int, int] = tuple(self.patch_embed.grid_size)
        else:
            self.stem = SphericalStem(image_size=image_size, patch_size=patch_size, dim=dim, pool_grid=pool_grid)
            self.grid_size = self.stem.grid_size
        num_tokens = self.grid_size[0] * self.grid_size[1]
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, num_tokens + 1, dim))  # CLS position first
        self.blocks = nn.ModuleList(
            make_block(dim=dim, heads=heads, mlp_ratio=mlp_ratio, qkv_bias=True, norm_eps=1e-6) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        init_transformer_weights(self)
        trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        # [paper, code] only the last k blocks train; the tokenizer, positions, CLS and the final
        # norm stay trainable, so gradients still flow through the frozen blocks.
        for block in self.blocks[: depth - trainable_blocks]:
            block.requires_grad_(False)
        # Built after the transformer init: NetVLAD initialises its own layers.
        self.head = SaliencyHead(dim=dim, clusters=clusters, out_dim=out_dim, variant=aggregator, heads=score_heads,
                                 weighting=score_weighting, aggregate_cls=aggregate_cls, token_l2=token_l2)

    def forward_features(self, image: Tensor, *, scores: ScoreMode | None = None) -> TowerFeatures:
        """image (B, 3, H, W), normalised -> final-norm tokens (CLS first) and, unless the score mode
        (default: the tower's own) is "none", per-head saliency scores."""
        h, w = self.image_size
        if image.ndim != 4 or tuple(image.shape[1:]) != (3, h, w):
            raise ValueError(f"image must be (B, 3, {h}, {w}), got shape {tuple(image.shape)}")
        mode = self.scores if scores is None else scores
        tokens = self.patch_embed(image) if self.tokenizer == "patch" else self.stem(image)  # (B, h*w, D)
        x = torch.cat([self.cls_token.expand(tokens.shape[0], -1, -1), tokens], dim=1) + self.pos_embed
        x, s = run_blocks(self.blocks, x, pos=None, scores=mode, has_cls=True, attention=self.attention)
        x = self.norm(x)
        if mode == "code_proxy":
            s = code_proxy_scores(self.blocks[-1], x, has_cls=True)
        return TowerFeatures(tokens=x, scores=s, has_cls=True, grid=self.grid_size)

    def forward_head(self, feats: TowerFeatures) -> TowerOutput:
        return self.head(feats)

    def forward(self, image: Tensor) -> TowerOutput:
        return self.forward_head(self.forward_features(image))

    def load_timm_state_dict(self, state: Mapping[str, Tensor], *, source: str) -> dict[str, list[str]]:
        """Copy a timm ViT state dict in, strictly: every key must fit except the ones we drop on purpose.

        Dropped: the checkpoint's classifier (`head.*`; our `head` is the aggregator and keeps
        its init) and, with the spherical tokenizer, the patch embedding (the stem starts from
        random weights [code]). The position table is resampled to the
        token grid (bicubic, antialiased, CLS position kept). Returns {"dropped": [...],
        "fresh": [...]} (fresh = our keys the checkpoint cannot provide, e.g. the stem).
        """
        # Our own `head.*` is the aggregator, which no ViT checkpoint has: it keeps its init.
        current = self.state_dict()
        own = {k: v for k, v in current.items() if not k.startswith("head.")}
        drop_prefixes = ("head.",) + (("patch_embed.",) if self.tokenizer == "spherical" else ())
        fresh_prefixes = ("stem.",) if self.tokenizer == "spherical" else ()
        dropped = sorted(k for k in state if k.startswith(drop_prefixes))
        fresh = sorted(k for k in own if k.startswith(fresh_prefixes))
        # Listed in model / file order: the first names then read like the top of the model.
        unexpected = [k for k in state if k not in own and k not in dropped]
        missing = [k for k in own if k not in state and k not in fresh]
        if unexpected or missing:
            parts = []
            if missing:
                parts.append(f"missing keys: {key_list(missing)}")
            if unexpected:
                parts.append(f"unexpected keys: {key_list(unexpected)}")
            raise CheckpointError(f"{source}: does not fit the image tower (a timm ViT state dict): {'; '.join(parts)}")
        new: dict[str, Tensor] = {k: own[k] for k in fresh}
        wrong: list[str] = []
        for key, target in own.items():
            if key in fresh:
                continue
            value = state[key]
            if key == "pos_embed":
                value = self._resample_pos_embed(value, source=source)
            if tuple(value.shape) != tuple(target.shape):
                wrong.append(f"{key} {tuple(value.shape)} vs model {tuple(target.shape)}")
                continue
            new[key] = value.to(dtype=target.dtype)
        if wrong:
            raise CheckpointError(f"{source}: wrong shapes: {key_list(wrong)}")
        new.update({k: v for k, v in current.items() if k.startswith("head.")})
        self.load_state_dict(new, strict=True)
        if dropped:
            log.info("pretrained %s: dropped %d keys on purpose: %s", source, len(dropped), ", ".join(dropped))
        if fresh:
            log.info("pretrained %s: %d keys start from random init: %s", source, len(fresh), ", ".join(fresh))
        return {"dropped": dropped, "fresh": fresh}

    def _resample_pos_embed(self, value: Tensor, *, source: str) -> Tensor:
        if value.ndim != 3 or value.shape[0] != 1 or value.shape[2] != self.dim:
            raise CheckpointError(
                f"{source}: pos_embed has shape {tuple(value.shape)}, expected (1, 1 + h*w, {self.dim})"
            )
        old = value.shape[1] - 1
        side = math.isqrt(old)
        if side * side != old:
            raise CheckpointError(f"{source}: pos_embed has {old} grid positions, not a square grid")
        if (side, side) == self.grid_size:
            return value
        return resample_abs_pos_embed(
            value.float(), new_size=list(self.grid_size), old_size=[side, side], num_prefix_tokens=1,
            interpolation="bicubic", antialias=True,
        )


def key_list(keys: Sequence[str], limit: int = 6) -> str:
    # No square brackets: the CLI prints messages through rich, which would read them as markup.
    shown = ", ".join(keys[:limit])
    return f"{shown}{f', ... (+{len(keys) - limit} more)' if len(keys) > limit else ''}"
