"""Moving a map that lives on one box's grid onto another box's grid (static shapes).

A g x g map on box ``(x1, y1, x2, y2)`` (continuous canvas pixels, ``geometry/boxes.py``) has
cell ``(p, q)`` centred at ``(x1 + (q + 0.5) w / g, y1 + (p + 0.5) h / g)``, as a RoIAlign
output or a mask head's logits are. :func:`resample_box_grid` samples such maps at the cell
centres of an s x s grid on other boxes: bilinear between the source cell centres (the value
of the nearest cell within half a cell of the source box's edge) and 0 outside the source box.
Both axes are separable, so it is two small contractions per pair.
"""

from __future__ import annotations

import jax.numpy as jnp


def _axis_weights(src_lo, src_hi, dst_lo, dst_hi, g: int, s: int):
    """(..., s, g) weights of the source cells for the s destination cell centres."""
    size = jnp.maximum(src_hi - src_lo, 1e-6)[..., None]
    t = dst_lo[..., None] + (jnp.arange(s) + 0.5) * ((dst_hi - dst_lo)[..., None] / s)
    inside = (t >= src_lo[..., None]) & (t <= src_hi[..., None])
    u = jnp.clip((t - src_lo[..., None]) / size * g - 0.5, 0.0, g - 1.0)
    w = jnp.maximum(1.0 - jnp.abs(u[..., None] - jnp.arange(g)), 0.0)
    return jnp.where(inside[..., None], w, 0.0)


def resample_box_grid(maps, src_boxes, dst_boxes, size: int):
    """maps (..., g, g, C) on ``src_boxes`` (..., 4) -> (..., size, size, C) on ``dst_boxes``
    (..., 4), as the module docstring says (the leading axes are matched, not broadcast)."""
    g = maps.shape[-2]
    if maps.shape[-3] != g:
        raise ValueError(f"resample_box_grid: square maps expected, got {maps.shape}")
    wy = _axis_weights(src_boxes[..., 1], src_boxes[..., 3], dst_boxes[..., 1],
                       dst_boxes[..., 3], g, size)
    wx = _axis_weights(src_boxes[..., 0], src_boxes[..., 2], dst_boxes[..., 0],
                       dst_boxes[..., 2], g, size)
    rows = jnp.einsum("...py,...yxc->...pxc", wy.astype(maps.dtype), maps)
    return jnp.einsum("...qx,...pxc->...pqc", wx.astype(maps.dtype), rows)
