"""The image normalisation of the backbone's weights (its "style"), in NumPy or JAX.

Styles:

* ``'caffe'`` (MSRA / Faster R-CNN caffe weights, the authors'): BGR minus the pixel means
  (102.9801, 115.9465, 122.7717), no scaling.
* ``'torchvision'``: RGB / 255, then the ImageNet mean and std.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

STYLES = ("caffe", "torchvision")


def check_style(style: str) -> str:
    """``style`` when it is one of :data:`STYLES`, else ValueError."""
    if style not in STYLES:
        raise ValueError(f"unknown style {style!r}; expected one of {STYLES}")
    return style


class PixelNormalisation(NamedTuple):
    """``out[..., c] = (image_in_order[..., c] * scale - mean[c]) / std[c]``.

    ``channel_order`` is the order the network expects ('BGR' or 'RGB'); mean/std are given in
    that order.
    """

    channel_order: str
    scale: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]


def pixel_normalisation(style: str) -> PixelNormalisation:
    """The input normalisation the weights of ``style`` were trained with."""
    if check_style(style) == "caffe":
        return PixelNormalisation("BGR", 1.0, (102.9801, 115.9465, 122.7717), (1.0, 1.0, 1.0))
    return PixelNormalisation("RGB", 1.0 / 255.0, (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))


def normalise_image(image_rgb_0_255, style: str, xp=jnp):
    """RGB image(s) in [0, 255], (..., H, W, 3) -> normalised float32 input of the backbone.

    ``xp`` is ``jax.numpy`` (default) or ``numpy``.
    """
    n = pixel_normalisation(style)
    x = xp.asarray(image_rgb_0_255, dtype=xp.float32)
    if n.channel_order == "BGR":
        x = x[..., ::-1]
    mean = xp.asarray(n.mean, dtype=xp.float32)
    std = xp.asarray(n.std, dtype=xp.float32)
    if n.scale != 1.0:
        x = x * xp.float32(n.scale)
    x = x - mean
    if n.std != (1.0, 1.0, 1.0):
        x = x / std
    return x
