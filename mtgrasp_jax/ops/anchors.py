"""Anchor generators: axis-aligned RPN anchors and oriented grasp anchors.

Coordinates follow ``geometry/boxes.py`` (continuous, 0-based, ``x`` right, ``y`` down, width
``x2 - x1`` without "+1") and ``geometry/grasps.py`` (``(cx, cy, w, h, theta)``, degrees).

RPN anchors: py-faster-rcnn's ``generate_anchors`` centres every anchor of feature cell
``(y, x)`` at pixel ``x * stride + (base_size - 1) / 2`` with inclusive "+1" sizes and rounds the
ratio-adjusted sizes to integers. This module uses the continuous equivalent instead: the anchor
centre is the centre of the cell, ``((x + 0.5) * stride, (y + 0.5) * stride)``, and the sizes are
not rounded: for ``ratio = h / w``,

    w = base_size * scale * sqrt(1 / ratio),   h = base_size * scale * sqrt(ratio),

so ``w * h = (base_size * scale) ** 2`` for every ratio. With the defaults (stride = base_size =
16) the centres differ from py-faster-rcnn's by 0.5 px and the sizes by its rounding only (at
most about 6%, for ratio 0.5, whose rounded base anchor is 23 x 12 instead of 22.6 x 11.3).
"""

from __future__ import annotations

import numpy as np


def base_anchors(base_size=16, scales=(8, 16, 32), ratios=(0.33, 0.5, 1, 2, 3)) -> np.ndarray:
    """The A = len(ratios) * len(scales) anchors of one cell, centred at the origin.

    Returns (A, 4) float32 x1y1x2y2, ordered ratio-major then scale (as py-faster-rcnn:
    ``a = ratio_index * len(scales) + scale_index``). ``ratio`` is height / width.
    """
    r = np.asarray(ratios, dtype=np.float64)[:, None]
    s = np.asarray(scales, dtype=np.float64)[None, :]
    w = (base_size * s * np.sqrt(1.0 / r)).reshape(-1)
    h = (base_size * s * np.sqrt(r)).reshape(-1)
    return np.stack([-0.5 * w, -0.5 * h, 0.5 * w, 0.5 * h], axis=-1).astype(np.float32)


def rpn_anchors(feat_h, feat_w, stride=16, base_size=16, scales=(8, 16, 32),
                ratios=(0.33, 0.5, 1, 2, 3)) -> np.ndarray:
    """All RPN anchors of a ``(feat_h, feat_w)`` feature map.

    Args:
      feat_h, feat_w: feature map size (ints); stride: input pixels per feature cell.
      base_size, scales, ratios: see :func:`base_anchors` (ratio = height / width).
    Returns:
      (feat_h * feat_w * A, 4) float32 x1y1x2y2 in input (canvas) pixels, ordered (y, x, a), so
      that an RPN head output (B, feat_h, feat_w, A * 4) reshaped to (B, feat_h * feat_w * A, 4)
      (or scores (B, feat_h, feat_w, A) -> (B, feat_h * feat_w * A)) lines up with it. The
      anchor of cell (y, x) is centred at ``((x + 0.5) * stride, (y + 0.5) * stride)``.
    """
    base = base_anchors(base_size, scales, ratios)
    cy = (np.arange(feat_h, dtype=np.float32) + 0.5) * stride
    cx = (np.arange(feat_w, dtype=np.float32) + 0.5) * stride
    shift = np.stack(np.broadcast_arrays(cx[None, :], cy[:, None], cx[None, :], cy[:, None]),
                     axis=-1)  # (h, w, 4)
    out = shift[:, :, None, :] + base[None, None, :, :]
    return out.reshape(-1, 4).astype(np.float32)


def default_grasp_angles(k=4) -> np.ndarray:
    """The k anchor angles ``-90 + (a + 0.5) * 180 / k`` degrees: -67.5, -22.5, 22.5, 67.5 for k=4.

    They tile (-90, 90] evenly; every angle is within ``90 / k`` of at least one of them.
    """
    return (-90.0 + (np.arange(k, dtype=np.float32) + 0.5) * (180.0 / k)).astype(np.float32)


def grasp_anchors(rois, grid=7, k=4, size=12.0, angles=None, xp=np):
    """Oriented grasp anchors of RoIs.

    Each RoI is divided into ``grid x grid`` equal cells (the cells of the pooled RoI feature
    map); each cell carries ``k`` square anchors of side ``size`` input pixels (NOT scaled with
    the RoI), centred at the cell centre, one per angle.

    Args:
      rois: (..., 4) x1y1x2y2 in input pixels.
      grid: cells per side; k: anchors per cell; size: anchor side in pixels.
      angles: optional (k,) degrees in (-90, 90]; default :func:`default_grasp_angles`.
      xp: ``numpy`` or ``jax.numpy``.
    Returns:
      (..., grid * grid * k, 5) ``(cx, cy, size, size, theta)``, ordered (iy, ix, a), so that a
      grasp head output (R, grid, grid, k * 5) reshaped to (R, grid * grid * k, 5) lines up. The
      anchor of cell (iy, ix) is centred at
      ``(x1 + (ix + 0.5) * (x2 - x1) / grid, y1 + (iy + 0.5) * (y2 - y1) / grid)``.
    """
    if angles is None:
        angles = default_grasp_angles(k)
    dtype = rois.dtype if hasattr(rois, "dtype") and rois.dtype.kind == "f" else np.float32
    angles = xp.asarray(angles, dtype=dtype)
    frac = xp.asarray((np.arange(grid) + 0.5) / grid, dtype=dtype)  # (grid,)
    x1, y1 = rois[..., 0, None], rois[..., 1, None]
    cx = x1 + frac * (rois[..., 2, None] - x1)  # (..., grid) over ix
    cy = y1 + frac * (rois[..., 3, None] - y1)  # (..., grid) over iy
    lead = cx.shape[:-1]
    shape = lead + (grid, grid, k)
    cx = xp.broadcast_to(cx[..., None, :, None], shape)
    cy = xp.broadcast_to(cy[..., :, None, None], shape)
    th = xp.broadcast_to(angles, shape)
    sz = xp.full(shape, size, dtype=dtype)
    out = xp.stack([cx, cy, sz, sz, th], axis=-1)
    return out.reshape(lead + (grid * grid * k, 5))
