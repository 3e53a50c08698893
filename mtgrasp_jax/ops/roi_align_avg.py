"""RoIAlignAvg, the RoI pooling of the authors' network (longcw's RoIAlign + a 2x2 mean).

For ``output_size = n`` (7), per box and axis (feature pixels, ``s = spatial_scale``):

* ``start = x1 s``, ``size = max(x2 s - x1 s + 1, 0)`` (a "+1" of one feature cell);
* n + 1 bilinear samples at ``start + p size / n``, ``p = 0..n`` (the first on ``x1 s``, the last
  on ``x2 s + 1``; no half-pixel offset, one sample per point);
* a sample at ``y < 0`` or ``y >= H`` (``x < 0`` or ``x >= W``) is 0; otherwise its lower tap is
  ``min(floor(y), H - 2)``, so a sample in ``[H - 1, H)`` is extrapolated linearly from rows
  ``H - 2`` and ``H - 1``;
* bin ``(p, q)`` of the output is the mean of the samples at its four corners
  (``avg_pool2d(2, stride 1)`` of the (n + 1) x (n + 1) grid).

Both steps are products of a y and an x factor, so, as ``ops/roi_align.py`` does, the op is two
dense contractions with per-axis weights (``roi_align.contract_grouped``): no gathers, and the
gradient reaches the features, not the boxes. Boxes are x1y1x2y2 input pixels (canvas pixels in
the network), ``docs/conventions.md``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mtgrasp_jax.ops.roi_align import contract_grouped


def _axis_weights(start, size, output_size: int, length: int):
    """(R,) start and size on one axis -> (R, output_size, length) weights of the 2x2-averaged
    corner samples (module docstring)."""
    p = jnp.arange(output_size + 1, dtype=jnp.float32)
    coord = start[:, None] + p[None, :] * size[:, None] / output_size        # (R, n + 1)
    inside = (coord >= 0.0) & (coord < length)
    low = jnp.maximum(jnp.minimum(jnp.floor(coord), length - 2), 0.0)
    frac = coord - low
    cells = jnp.arange(length, dtype=jnp.float32)[None, None, :]
    w = (jnp.where(cells == low[..., None], 1.0 - frac[..., None], 0.0)
         + jnp.where(cells == low[..., None] + 1.0, frac[..., None], 0.0))
    w = jnp.where(inside[..., None], w, 0.0)                                # (R, n + 1, L)
    return 0.5 * (w[:, :-1] + w[:, 1:])


def roi_align_avg_weights(boxes, feature_height: int, feature_width: int, output_size: int = 7,
                          spatial_scale: float = 1.0 / 16):
    """(R, 4) boxes -> (wy (R, n, H), wx (R, n, W)): ``out[r, p, q] = sum_hw wy[r, p, h]
    wx[r, q, w] features[h, w]``. No gradient to the boxes."""
    boxes = jax.lax.stop_gradient(jnp.asarray(boxes, jnp.float32))
    x1, y1 = boxes[:, 0] * spatial_scale, boxes[:, 1] * spatial_scale
    w = jnp.maximum(boxes[:, 2] * spatial_scale - x1 + 1.0, 0.0)
    h = jnp.maximum(boxes[:, 3] * spatial_scale - y1 + 1.0, 0.0)
    return (_axis_weights(y1, h, output_size, feature_height),
            _axis_weights(x1, w, output_size, feature_width))


def roi_align_avg_per_image(features, boxes, output_size: int = 7,
                            spatial_scale: float = 1.0 / 16):
    """RoIAlignAvg of boxes grouped per image: features (B, H, W, C) NHWC, boxes (B, N, 4)
    (``boxes[b]`` from image b) -> (B, N, output_size, output_size, C)."""
    b, h, w, c = features.shape
    n = boxes.shape[1]
    wy, wx = roi_align_avg_weights(boxes.reshape(b * n, 4), h, w, output_size, spatial_scale)
    out = contract_grouped(features, wy.reshape(b, n, output_size, h),
                           wx.reshape(b, n, output_size, w))
    return out.reshape(b, n, output_size, output_size, c)
