"""Test-time flips (``model.test.tta_views``; not in the paper): the views and their maps.

A view is a flip of each image WITHIN its valid region (the padding of the canvas stays where it
is), so a box of view v maps back with ``geometry.boxes.flip_boxes`` on the same valid size.
The views, in order: identity, horizontal flip, vertical flip, both (a half turn). The synthetic
and VMRD training pipelines flip at random (``data.augment_flip``, ``data.augment_rot90``), so
the network has seen every view; ``MultiTaskNet.predict`` averages its class probabilities,
class boxes, duplicate probabilities and relation probabilities over the first
``test.tta_views`` views (1, 2 or 4).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

VIEWS: tuple[tuple[bool, bool], ...] = ((False, False), (True, False), (False, True),
                                        (True, True))  # (horizontal, vertical)


def views(n: int) -> tuple[tuple[bool, bool], ...]:
    """The first n views; n must be 1, 2 or 4."""
    if n not in (1, 2, 4):
        raise ValueError(f"model.test.tta_views must be 1, 2 or 4, got {n!r}")
    return VIEWS[:n]


def flip_within(images, image_size, horizontal: bool, vertical: bool):
    """images (B, Hc, Wc, C), image_size (B, 2) int (h, w) valid -> the images flipped inside
    their valid (h, w) top-left region; pixels outside it are unchanged."""
    b, hc, wc = images.shape[:3]
    if not (horizontal or vertical):
        return images
    row, col = jnp.arange(hc)[None, :], jnp.arange(wc)[None, :]
    h, w = image_size[:, 0:1], image_size[:, 1:2]
    src_row = jnp.where(row < h, h - 1 - row, row) if vertical else jnp.broadcast_to(row, (b, hc))
    src_col = jnp.where(col < w, w - 1 - col, col) if horizontal else jnp.broadcast_to(col, (b, wc))
    flipped = jax.vmap(lambda im, r, c: im[r][:, c])(images, src_row, src_col)
    inside = (row < h)[:, :, None] & (col < w)[:, None, :]                # (B, Hc, Wc)
    return jnp.where(inside[..., None], flipped, images)
