"""Grasp rectangles: the one angle convention, corner conversion, and the paper's Eq. 1.

Convention (the one definition)
-------------------------------
A grasp is the 5-tuple ``(cx, cy, w, h, theta)`` in pixels of its image (x right, y down):

* ``(cx, cy)``: the rectangle's centre;
* ``w``: the length of the edge along which the gripper opens (the VMRD edge p1 -> p2);
* ``h``: the jaw size (the edge p2 -> p3);
* ``theta``: the direction of the opening edge p1 -> p2, in **degrees**, measured in image
  coordinates as ``atan2(y2 - y1, x2 - x1)``. Because y points down, a positive theta turns
  *clockwise on screen* (the OpenCV convention). A rectangle is the same under theta +- 180, so
  theta is normalised into ``(-90, 90]``.

Corners, in VMRD order (p1, p2, p3, p4), with ``u = (cos theta, sin theta)`` (opening direction)
and ``v = (-sin theta, cos theta)`` (jaw direction):
``p1 = c - u w/2 - v h/2``, ``p2 = c + u w/2 - v h/2``, ``p3 = c + u w/2 + v h/2``,
``p4 = c - u w/2 + v h/2``. So ``p2 - p1 = w u`` and ``p3 - p2 = h v``; the jaws are the edges
p2 -> p3 and p4 -> p1.

Round trips: 5-tuple -> corners -> 5-tuple is exact (up to float rounding). Corners -> 5-tuple ->
corners gives the same rectangle; when the VMRD edge p1 -> p2 points into the other half plane,
normalising theta by 180 degrees starts the corner list at p3 instead of p1.

Every function takes ``xp`` (``numpy`` or ``jax.numpy``) and arbitrary leading dimensions.
"""

from __future__ import annotations

import numpy as np


def normalize_angle(theta, xp=np):
    """Map angles in degrees into ``(-90, 90]`` (period 180)."""
    t = xp.mod(theta + 90.0, 180.0) - 90.0  # [-90, 90)
    return xp.where(t <= -90.0, t + 180.0, t)


def angle_difference(theta_a, theta_b, xp=np):
    """Signed difference ``theta_a - theta_b`` wrapped into ``(-90, 90]`` (period 180), degrees."""
    return normalize_angle(theta_a - theta_b, xp)


def corners_to_rect(corners, xp=np):
    """VMRD corners -> 5-tuple.

    Args:
      corners: (..., 4, 2) points p1..p4 in order, or (..., 8) ``x1 y1 x2 y2 x3 y3 x4 y4``.
    Returns:
      (..., 5) ``(cx, cy, w, h, theta)``: centre = midpoint of p1 and p3; ``w = |p2 - p1|``,
      ``h = |p3 - p2|``, ``theta`` = direction of p1 -> p2 (module docstring).
    """
    if corners.shape[-1] == 8:
        corners = corners.reshape(corners.shape[:-1] + (4, 2))
    p1, p2, p3 = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :]
    c = 0.5 * (p1 + p3)
    e12 = p2 - p1
    e23 = p3 - p2
    w = xp.sqrt(xp.sum(e12 * e12, axis=-1))
    h = xp.sqrt(xp.sum(e23 * e23, axis=-1))
    theta = normalize_angle(xp.degrees(xp.arctan2(e12[..., 1], e12[..., 0])), xp)
    return xp.stack([c[..., 0], c[..., 1], w, h, theta], axis=-1)


def rect_to_corners(rects, xp=np):
    """5-tuple -> corners.

    Args: rects: (..., 5) ``(cx, cy, w, h, theta)``. Returns (..., 4, 2) p1..p4 (module docstring).
    """
    cx, cy, w, h = rects[..., 0], rects[..., 1], rects[..., 2], rects[..., 3]
    t = xp.radians(rects[..., 4])
    ux, uy = xp.cos(t), xp.sin(t)
    vx, vy = -uy, ux
    hw, hh = 0.5 * w, 0.5 * h
    px = xp.stack([cx - ux * hw - vx * hh, cx + ux * hw - vx * hh,
                   cx + ux * hw + vx * hh, cx - ux * hw + vx * hh], axis=-1)
    py = xp.stack([cy - uy * hw - vy * hh, cy + uy * hw - vy * hh,
                   cy + uy * hw + vy * hh, cy - uy * hw + vy * hh], axis=-1)
    return xp.stack([px, py], axis=-1)


def encode(grasps, anchors, k, std=0.4, xp=np):
    """Paper Eq. 1 targets of ``grasps`` relative to oriented ``anchors``.

    ``dx = (x - xa) / wa``, ``dy = (y - ya) / ha``, ``dw = log(w / wa)``, ``dh = log(h / ha)``,
    ``dtheta = wrap(theta - theta_a) / (90 / k)``, each then divided by ``std`` (a scalar or a
    5-vector; 0.4 in the reference). ``wrap`` takes the difference into (-90, 90].

    Args: grasps, anchors: (..., 5) ``(cx, cy, w, h, theta)`` broadcastable; k: anchors per cell.
    Returns (..., 5) deltas. Sizes are floored at 1e-6 so padded slots stay finite.
    """
    wa = xp.maximum(anchors[..., 2], 1e-6)
    ha = xp.maximum(anchors[..., 3], 1e-6)
    d = xp.stack([
        (grasps[..., 0] - anchors[..., 0]) / wa,
        (grasps[..., 1] - anchors[..., 1]) / ha,
        xp.log(xp.maximum(grasps[..., 2], 1e-6) / wa),
        xp.log(xp.maximum(grasps[..., 3], 1e-6) / ha),
        angle_difference(grasps[..., 4], anchors[..., 4], xp) / (90.0 / k),
    ], axis=-1)
    return d / xp.asarray(std, dtype=d.dtype)


def decode(deltas, anchors, k, std=0.4, clip=None, xp=np, mean=None, normalise=True):
    """Inverse of :func:`encode` (paper Eq. 1); theta is normalised into (-90, 90].

    ``x = dx wa + xa``, ``y = dy ha + ya``, ``w = exp(dw) wa``, ``h = exp(dh) ha``,
    ``theta = dtheta (90 / k) + theta_a``, after multiplying the deltas by ``std``.
    ``clip`` optionally bounds dw, dh before exp (default: ``boxes.BBOX_XFORM_CLIP``; ``inf``:
    no bound).

    ``mean`` (5,) and ``normalise = False`` reproduce the authors' test-time decoding for
    scoring their checkpoints as they did (``configs/vmrd_authors.py``): ``deltas * std +
    mean`` and theta left unwrapped.

    Args: deltas, anchors: (..., 5) broadcastable. Returns (..., 5) grasps.
    """
    from mtgrasp_jax.geometry.boxes import BBOX_XFORM_CLIP

    clip = BBOX_XFORM_CLIP if clip is None else clip
    d = deltas * xp.asarray(std, dtype=deltas.dtype)
    if mean is not None:
        d = d + xp.asarray(mean, dtype=deltas.dtype)
    theta = d[..., 4] * (90.0 / k) + anchors[..., 4]
    return xp.stack([
        d[..., 0] * anchors[..., 2] + anchors[..., 0],
        d[..., 1] * anchors[..., 3] + anchors[..., 1],
        xp.exp(xp.minimum(d[..., 2], clip)) * anchors[..., 2],
        xp.exp(xp.minimum(d[..., 3], clip)) * anchors[..., 3],
        normalize_angle(theta, xp) if normalise else theta,
    ], axis=-1)


def transform_points_affine(points, matrix, xp=np):
    """Apply a 2x3 affine ``matrix`` to points (..., 2)."""
    m = xp.asarray(matrix)
    return points @ m[:, :2].T + m[:, 2]
