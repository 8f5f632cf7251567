"""Fitting stored images to the model's input size without a silent change of aspect ratio.

A stored image whose aspect ratio (W/H) differs from the model input's by more than
ASPECT_TOLERANCE is refused (`check_aspect`, a ConfigError naming both sizes) unless
`data.resize` says how to fit it (`fit_image`):
- stretch: resize both axes to the input (the aspect changes, every pixel is kept);
- pad: scale to fit inside the input, keep the aspect, pad the rest with `fill` (the loaders
  pass the normalisation mean, so the padding reads 0 after normalising);
- crop: scale to cover the input, keep the aspect, cut the centre.
Within the tolerance every mode resizes directly (a rounding of the size, not a distortion).
Pure functions on arrays (OpenCV's resize), no torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import cv2
import numpy as np

from orchestrator.errors import ConfigError

ResizeMode = Literal["error", "stretch", "pad", "crop"]
ASPECT_TOLERANCE = 0.01  # relative difference of W/H above which an aspect change must be asked for


def aspect_differs(stored: Sequence[int], size: Sequence[int]) -> bool:
    """True when (H, W) `stored` and `size` differ in aspect ratio by more than ASPECT_TOLERANCE."""
    a = stored[1] / stored[0]
    b = size[1] / size[0]
    return abs(a / b - 1.0) > ASPECT_TOLERANCE


def check_aspect(*, stored: Sequence[int], size: Sequence[int], mode: ResizeMode, where: str) -> None:
    """ConfigError when the aspect would change and `mode` is "error"; `where` names the images."""
    if mode == "error" and aspect_differs(stored, size):
        raise ConfigError(
            f"{where}: images are {stored[0]}x{stored[1]} (aspect {stored[1] / stored[0]:.3f}), the model input "
            f"model.image_size is {size[0]}x{size[1]} (aspect {size[1] / size[0]:.3f}); set data.resize to stretch, "
            f"pad or crop, or model.image_size to the images' aspect"
        )


def fit_image(image: np.ndarray, *, size: Sequence[int], mode: ResizeMode, fill: Sequence[float] = (0.0, 0.0, 0.0)
              ) -> np.ndarray:
    """`image` (H, W, C) resized to `size` (H, W) as `mode` says (see the module docstring).

    `fill` is the padding value per channel, in the image's own channel order and dtype range.
    """
    h, w = int(size[0]), int(size[1])
    ih, iw = image.shape[:2]
    if (ih, iw) == (h, w):
        return image
    if mode == "stretch" or not aspect_differs((ih, iw), (h, w)):
        return _resize(image, h, w)
    if mode == "error":
        raise ValueError(f"image {ih}x{iw} to {h}x{w} changes the aspect ratio; choose stretch, pad or crop")
    if mode == "pad":
        scale = min(h / ih, w / iw)
        nh, nw = min(h, max(1, round(ih * scale))), min(w, max(1, round(iw * scale)))
        inner = _resize(image, nh, nw)
        out = np.empty((h, w, *image.shape[2:]), dtype=image.dtype)
        out[...] = np.asarray(fill, dtype=image.dtype)
        top, left = (h - nh) // 2, (w - nw) // 2
        out[top:top + nh, left:left + nw] = inner
        return out
    if mode == "crop":
        scale = max(h / ih, w / iw)
        nh, nw = max(h, round(ih * scale)), max(w, round(iw * scale))
        big = _resize(image, nh, nw)
        top, left = (nh - h) // 2, (nw - w) // 2
        return np.ascontiguousarray(big[top:top + h, left:left + w])
    raise ValueError(f"unknown resize mode {mode!r}")


def _resize(image: np.ndarray, h: int, w: int) -> np.ndarray:
    if image.shape[:2] == (h, w):
        return image
    shrink = h < image.shape[0] or w < image.shape[1]
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
