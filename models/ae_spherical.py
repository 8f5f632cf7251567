"""AE-Spherical image encoder (METHOD.md section 8): SphereResNet-18 -> SE attention -> NetVLAD.

Every convolution of the ResNet-18 layout is a `SphereConv2d` (taps on the sphere's tangent
plane, longitude wrapping at the seam) and the stem's max-pool samples the same spherical taps,
so the encoder sees the equirectangular panorama without its polar stretching. The backbone
keeps torchvision's ResNet-18 module names (a sphere conv adds one `.conv` level), which lets
a torchvision ImageNet state dict load strictly (`load_torchvision_state_dict`).

`SphereImageTower` has the interface of the SaliencyI2PLoc towers (forward_features,
forward_head, a `head` holding the aggregator), so that `models.i2ploc.SaliencyI2PLoc` pairs it
with the PointNetVLAD tower (`models.pointnetvlad`) as it pairs its own towers.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import torch.nn.functional as F
from torch import Tensor, nn

from models.image_tower import CheckpointError
from models.netvlad import SEAttention
from models.pointnetvlad import PointNetVLADTower
from models.saliency import TowerOutput, plain_netvlad_head
from models.spherical import SphereConv2d, gather_taps, sphere_sampling_grid
from models.transformer import TowerFeatures

log = logging.getLogger(__name__)

RESNET18_BLOCKS = (2, 2, 2, 2)
RESNET18_WIDTHS = (64, 128, 256, 512)


class SphereMaxPool2d(nn.Module):
    """k x k max-pool over the spherical taps of `SphereConv2d` (same grid, max instead of a conv)."""

    def __init__(self, *, input_size: tuple[int, int], kernel_size: int = 3, stride: int = 2) -> None:
        super().__init__()
        h, w = input_size
        self.output_size, self.kernel_size = (h // stride, w // stride), kernel_size
        # SphereConv2d's tap geometry: derived, not learned, so kept out of state dicts
        taps = sphere_sampling_grid(height=h, width=w, kernel_size=kernel_size, stride=stride)
        self.register_buffer("grid", taps, persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        return F.max_pool2d(gather_taps(x, self.grid), kernel_size=self.kernel_size, stride=self.kernel_size)


def _sphere_conv(c_in: int, c_out: int, size: tuple[int, int], *, kernel_size: int, stride: int) -> SphereConv2d:
    # bias=False: a BatchNorm follows every convolution of the ResNet layout.
    return SphereConv2d(in_channels=c_in, out_channels=c_out, input_size=size, kernel_size=kernel_size,
                        stride=stride, bias=False)


class SphereBasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs, identity or 1x1 projection shortcut) on the sphere."""

    def __init__(self, *, c_in: int, c_out: int, input_size: tuple[int, int], stride: int) -> None:
        super().__init__()
        self.conv1 = _sphere_conv(c_in, c_out, input_size, kernel_size=3, stride=stride)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = _sphere_conv(c_out, c_out, self.conv1.output_size, kernel_size=3, stride=1)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                _sphere_conv(c_in, c_out, input_size, kernel_size=1, stride=stride), nn.BatchNorm2d(c_out)
            )
        self.output_size = self.conv1.output_size

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        shortcut = x if self.downsample is None else self.downsample(x)
        return F.relu(out + shortcut)


class SphereResNet(nn.Module):
    """ResNet (basic blocks) without classifier on an equirectangular image; output stride 32."""

    def __init__(
        self, *, image_size: tuple[int, int], widths: Sequence[int] = RESNET18_WIDTHS,
        blocks: Sequence[int] = RESNET18_BLOCKS,
    ) -> None:
        super().__init__()
        h, w = image_size
        if h % 32 or w % 32:
            raise ValueError(f"SphereResNet halves the grid 5 times: image_size must be a multiple of 32, got {image_size}")
        if len(widths) != 4 or len(blocks) != 4:
            raise ValueError(f"SphereResNet has 4 stages: got {len(widths)} widths and {len(blocks)} block counts")
        self.image_size = (h, w)
        self.conv1 = _sphere_conv(3, widths[0], self.image_size, kernel_size=7, stride=2)
        self.bn1 = nn.BatchNorm2d(widths[0])
        self.maxpool = SphereMaxPool2d(input_size=self.conv1.output_size, kernel_size=3, stride=2)
        size, c_in = self.maxpool.output_size, widths[0]
        for stage, (c_out, n) in enumerate(zip(widths, blocks, strict=True)):
            layer = []
            for b in range(n):
                block = SphereBasicBlock(c_in=c_in, c_out=c_out, input_size=size,
                                         stride=2 if (stage > 0 and b == 0) else 1)
                layer.append(block)
                size, c_in = block.output_size, c_out
            self.add_module(f"layer{stage + 1}", nn.Sequential(*layer))
        self.out_channels = c_in
        self.grid_size: tuple[int, int] = size

    def forward(self, image: Tensor) -> Tensor:
        x = self.maxpool(F.relu(self.bn1(self.conv1(image))))
        for stage in range(1, 5):
            x = getattr(self, f"layer{stage}")(x)
        return x  # (B, C, H/32, W/32)

    def load_torchvision_state_dict(self, state: Mapping[str, Tensor], *, source: str) -> dict[str, list[str]]:
        """Copy a torchvision ResNet state dict in, strictly; drops the classifier (`fc.*`) on purpose.

        A sphere conv holds its kernel under `<name>.conv.weight` where torchvision has
        `<name>.weight`; the kernels have the same shape, only the taps move onto the sphere.
        """
        own = self.state_dict()
        sphere_keys = {f"{name}.conv.weight": f"{name}.weight" for name, m in self.named_modules()
                       if isinstance(m, SphereConv2d)}
        theirs_of = {k: sphere_keys.get(k, k) for k in own}
        dropped = sorted(k for k in state if k.startswith("fc."))
        expected = set(theirs_of.values())
        missing = [k for k, t in theirs_of.items() if t not in state]
        unexpected = [k for k in state if k not in expected and k not in dropped]
        if missing or unexpected:
            raise CheckpointError(f"{source}: does not fit the SphereResNet (a torchvision ResNet state dict): "
                                  f"{len(missing)} missing keys {missing[:4]}, {len(unexpected)} unexpected keys "
                                  f"{unexpected[:4]}".replace("[", "(").replace("]", ")"))
        wrong = [f"{t} {tuple(state[t].shape)} vs model {tuple(own[k].shape)}"
                 for k, t in theirs_of.items() if tuple(state[t].shape) != tuple(own[k].shape)]
        if wrong:
            raise CheckpointError(f"{source}: wrong shapes: {', '.join(wrong[:4])}")
        self.load_state_dict({k: state[t].to(dtype=own[k].dtype) for k, t in theirs_of.items()}, strict=True)
        if dropped:
            log.info("pretrained %s: dropped %d keys on purpose: %s", source, len(dropped), ", ".join(dropped))
        return {"dropped": dropped, "fresh": []}


class SphereImageTower(nn.Module):
    """SphereResNet -> SE over the channels -> classic NetVLAD (`SaliencyHead` without scores).

    `forward_features` gives the (B, h*w, C) local features, `forward_head` the descriptor, as
    the SaliencyI2PLoc towers do, so `SaliencyI2PLoc` holds this tower unchanged.
    """

    def __init__(self, *, image_size: tuple[int, int], widths: Sequence[int], clusters: int, out_dim: int,
                 se_reduction: int = 8) -> None:
        super().__init__()
        self.image_size = tuple(image_size)
        self.backbone = SphereResNet(image_size=image_size, widths=widths)
        self.attention = SEAttention(channels=self.backbone.out_channels, reduction=se_reduction)
        self.grid_size = self.backbone.grid_size
        self.has_cls = False
        self.head = plain_netvlad_head(dim=self.backbone.out_channels, clusters=clusters, out_dim=out_dim,
                                       variant="netvlad")

    def forward_features(self, image: Tensor) -> TowerFeatures:
        h, w = self.image_size
        if image.ndim != 4 or tuple(image.shape[1:]) != (3, h, w):
            raise ValueError(f"image must be (B, 3, {h}, {w}), got shape {tuple(image.shape)}")
        x = self.attention(self.backbone(image))
        return TowerFeatures(tokens=x.flatten(2).transpose(1, 2), scores=None, has_cls=False, grid=self.grid_size)

    def forward_head(self, feats: TowerFeatures) -> TowerOutput:
        return self.head(feats)

    def forward(self, image: Tensor) -> TowerOutput:
        return self.forward_head(self.forward_features(image))

    def load_pretrained(self, state: Mapping[str, Tensor], *, source: str) -> dict[str, list[str]]:
        """A torchvision ResNet-18 state dict into the SphereResNet (strict, fc dropped; SE and NetVLAD fresh)."""
        return self.backbone.load_torchvision_state_dict(state, source=source)


def ae_spherical_towers(*, image_size: tuple[int, int], image_widths: Sequence[int], point_widths: Sequence[int],
                        stn_widths: Sequence[int], clusters: int, out_dim: int) -> tuple[nn.Module, nn.Module]:
    """(SphereResNet image tower, PointNetVLAD point tower) of AE-Spherical / SCNN-Contrast."""
    image = SphereImageTower(image_size=image_size, widths=image_widths, clusters=clusters, out_dim=out_dim)
    point = PointNetVLADTower(widths=point_widths, stn_widths=stn_widths, clusters=clusters, out_dim=out_dim)
    return image, point
