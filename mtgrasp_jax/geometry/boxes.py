"""Axis-aligned boxes.

Convention (the one definition): a box is ``(x1, y1, x2, y2)`` in continuous, 0-based pixel
coordinates of the image it belongs to, ``x`` to the right, ``y`` down; width ``x2 - x1`` and
height ``y2 - y1`` (no "+1"). VMRD's 1-based inclusive XML boxes are converted on reading by
subtracting 1 from every coordinate (``data/vmrd.py``).

Every function takes ``xp`` (``numpy`` or ``jax.numpy``) and works on arbitrary leading batch
dimensions. :class:`BoxConvention` names the arithmetic a caller follows: :data:`CONTINUOUS`
(the above) or :data:`PY_FASTER_RCNN` (the authors' inclusive "+1" sizes, the functions at the
end of this module); code that supports both takes a convention instead of a flag.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

# Faster R-CNN's clamp on the predicted log-size deltas before exp().
BBOX_XFORM_CLIP = math.log(1000.0 / 16.0)


def area(boxes, xp=np):
    """boxes: (..., 4) -> (...,) area ``(x2 - x1) * (y2 - y1)``, zero for inverted boxes."""
    return _area(boxes, xp, inclusive=False)


def _area(boxes, xp, inclusive: bool):
    w = boxes[..., 2] - boxes[..., 0]
    h = boxes[..., 3] - boxes[..., 1]
    if inclusive:
        w, h = w + 1.0, h + 1.0
    return xp.maximum(w, 0.0) * xp.maximum(h, 0.0)


def pairwise_iou(boxes_a, boxes_b, valid_a=None, valid_b=None, xp=np):
    """IoU of every box in ``boxes_a`` with every box in ``boxes_b``.

    Args:
      boxes_a: (..., N, 4) x1y1x2y2. boxes_b: (..., M, 4).
      valid_a: optional (..., N) bool; valid_b: optional (..., M) bool. Pairs involving an
        invalid (padding) box get IoU 0 (not -1), so ``max`` over them is still well defined.
    Returns:
      (..., N, M) float IoU; 0 where the union is empty.
    """
    return _pairwise_iou(boxes_a, boxes_b, valid_a, valid_b, xp, inclusive=False)


def _pairwise_iou(boxes_a, boxes_b, valid_a, valid_b, xp, inclusive: bool):
    a = boxes_a[..., :, None, :]
    b = boxes_b[..., None, :, :]
    iw = xp.minimum(a[..., 2], b[..., 2]) - xp.maximum(a[..., 0], b[..., 0])
    ih = xp.minimum(a[..., 3], b[..., 3]) - xp.maximum(a[..., 1], b[..., 1])
    if inclusive:
        iw, ih = iw + 1.0, ih + 1.0
    inter = xp.maximum(iw, 0.0) * xp.maximum(ih, 0.0)
    union = (_area(boxes_a, xp, inclusive)[..., :, None]
             + _area(boxes_b, xp, inclusive)[..., None, :] - inter)
    iou = xp.where(union > 0, inter / xp.where(union > 0, union, 1.0), 0.0)
    if valid_a is not None:
        iou = xp.where(valid_a[..., :, None], iou, 0.0)
    if valid_b is not None:
        iou = xp.where(valid_b[..., None, :], iou, 0.0)
    return iou


def _centre_size(boxes):
    w = boxes[..., 2] - boxes[..., 0]
    h = boxes[..., 3] - boxes[..., 1]
    return boxes[..., 0] + 0.5 * w, boxes[..., 1] + 0.5 * h, w, h


def encode(boxes, anchors, stds=(1.0, 1.0, 1.0, 1.0), xp=np):
    """Faster R-CNN regression targets of ``boxes`` relative to ``anchors``.

    ``dx = (x - xa) / wa / sx``, ``dy = (y - ya) / ha / sy``, ``dw = log(w / wa) / sw``,
    ``dh = log(h / ha) / sh`` with centres (x, y) and sizes (w, h) and ``stds = (sx, sy, sw, sh)``.

    Args: boxes, anchors: (..., 4) x1y1x2y2 (broadcastable). Returns (..., 4) deltas.
    Degenerate sizes are floored at 1e-6 so that padded slots give finite (ignored) targets.
    """
    x, y, w, h = _centre_size(boxes)
    xa, ya, wa, ha = _centre_size(anchors)
    wa = xp.maximum(wa, 1e-6)
    ha = xp.maximum(ha, 1e-6)
    d = xp.stack(
        [(x - xa) / wa, (y - ya) / ha,
         xp.log(xp.maximum(w, 1e-6) / wa), xp.log(xp.maximum(h, 1e-6) / ha)], axis=-1)
    return d / xp.asarray(stds, dtype=d.dtype)


def decode(deltas, anchors, stds=(1.0, 1.0, 1.0, 1.0), clip=BBOX_XFORM_CLIP, xp=np):
    """Inverse of :func:`encode`; dw, dh are clamped to ``clip`` before ``exp``.

    Args: deltas: (..., 4); anchors: (..., 4) x1y1x2y2 (broadcastable). Returns (..., 4) x1y1x2y2.
    """
    d = deltas * xp.asarray(stds, dtype=deltas.dtype)
    xa, ya, wa, ha = _centre_size(anchors)
    x = d[..., 0] * wa + xa
    y = d[..., 1] * ha + ya
    w = xp.exp(xp.minimum(d[..., 2], clip)) * wa
    h = xp.exp(xp.minimum(d[..., 3], clip)) * ha
    return xp.stack([x - 0.5 * w, y - 0.5 * h, x + 0.5 * w, y + 0.5 * h], axis=-1)


def clip_to_image(boxes, height, width, xp=np):
    """Clip x1y1x2y2 boxes (..., 4) to ``[0, width] x [0, height]``.

    ``height``/``width`` may be scalars or arrays broadcastable to ``boxes[..., 0]`` (e.g. the
    valid image size per batch element inside a padded canvas).
    """
    x1 = xp.clip(boxes[..., 0], 0.0, width)
    y1 = xp.clip(boxes[..., 1], 0.0, height)
    x2 = xp.clip(boxes[..., 2], 0.0, width)
    y2 = xp.clip(boxes[..., 3], 0.0, height)
    return xp.stack([x1, y1, x2, y2], axis=-1)


def union_box(boxes_a, boxes_b, xp=np):
    """Smallest box containing both: (..., 4), (..., 4) -> (..., 4)."""
    return xp.concatenate(
        [xp.minimum(boxes_a[..., :2], boxes_b[..., :2]),
         xp.maximum(boxes_a[..., 2:], boxes_b[..., 2:])], axis=-1)


def box_coverage_grid(boxes, frames, grid: int, xp=np):
    """Share of each cell of a ``grid`` x ``grid`` partition of ``frames`` covered by ``boxes``.

    boxes, frames: (..., 4) x1y1x2y2 in the same pixels. Returns (..., grid, grid) in [0, 1],
    rows = y. Cells split the frame evenly (like RoIAlign's bins); the coverage of a cell is
    exact: (x overlap / cell width) * (y overlap / cell height). A degenerate frame gives 0.
    """
    def axis(lo, hi, f_lo, f_hi):
        t = xp.arange(grid + 1, dtype=xp.float32) / grid
        edges = f_lo[..., None] + (f_hi - f_lo)[..., None] * t           # (..., grid + 1)
        a, b = edges[..., :-1], edges[..., 1:]
        overlap = xp.clip(xp.minimum(b, hi[..., None]) - xp.maximum(a, lo[..., None]), 0, None)
        size = b - a
        return xp.where(size > 0, overlap / xp.where(size > 0, size, 1), 0)

    boxes = xp.asarray(boxes, xp.float32)
    frames = xp.asarray(frames, xp.float32)
    mx = axis(boxes[..., 0], boxes[..., 2], frames[..., 0], frames[..., 2])
    my = axis(boxes[..., 1], boxes[..., 3], frames[..., 1], frames[..., 3])
    return my[..., :, None] * mx[..., None, :]


# --- py-faster-rcnn's inclusive "+1" arithmetic (the authors' network) -----------------------
#
# py-faster-rcnn (and the authors' code built on it) treats x1..x2 as inclusive pixel indices:
# width ``x2 - x1 + 1``, clipping to the last pixel ``W - 1``. The functions below reproduce that
# arithmetic, operation for operation, for a network that must compute exactly what theirs does;
# the rest of the project keeps the continuous convention above.


def area_plus_one(boxes, xp=np):
    """boxes: (..., 4) -> (...,) ``(x2 - x1 + 1) * (y2 - y1 + 1)``, each side floored at 0."""
    return _area(boxes, xp, inclusive=True)


def pairwise_iou_plus_one(boxes_a, boxes_b, valid_a=None, valid_b=None, xp=np):
    """IoU with "+1" sizes, as the authors' NMS kernel (``nms_cuda_kernel.cu`` devIoU).

    ``inter = max(min(x2) - max(x1) + 1, 0) * max(min(y2) - max(y1) + 1, 0)``,
    ``iou = inter / (area_a + area_b - inter)`` with :func:`area_plus_one` areas. For boxes with
    ``x2 >= x1 - 1`` and ``y2 >= y1 - 1`` (all the kernel ever sees) this is devIoU exactly; the
    kernel does not floor the areas at 0.

    Args / returns as :func:`pairwise_iou`: (..., N, 4), (..., M, 4), optional valid masks
    -> (..., N, M); 0 where the union is not positive and for pairs with an invalid box.
    """
    return _pairwise_iou(boxes_a, boxes_b, valid_a, valid_b, xp, inclusive=True)


def encode_plus_one(boxes, anchors, stds=(1.0, 1.0, 1.0, 1.0), xp=np):
    """py-faster-rcnn's ``bbox_transform`` (the authors' training targets), the inverse of
    :func:`decode_plus_one`: sizes ``x2 - x1 + 1``, centres ``x1 + 0.5 w``; ``dx = (x - xa) /
    wa``, ``dw = log(w / wa)``, then divided by ``stds``. Sizes are floored at 1e-6 so that
    padded slots give finite (ignored) targets.

    Args: boxes, anchors: (..., 4) x1y1x2y2 (broadcastable). Returns (..., 4) deltas.
    """
    w = xp.maximum(boxes[..., 2] - boxes[..., 0] + 1.0, 1e-6)
    h = xp.maximum(boxes[..., 3] - boxes[..., 1] + 1.0, 1e-6)
    wa = xp.maximum(anchors[..., 2] - anchors[..., 0] + 1.0, 1e-6)
    ha = xp.maximum(anchors[..., 3] - anchors[..., 1] + 1.0, 1e-6)
    x, y = boxes[..., 0] + 0.5 * w, boxes[..., 1] + 0.5 * h
    xa, ya = anchors[..., 0] + 0.5 * wa, anchors[..., 1] + 0.5 * ha
    d = xp.stack([(x - xa) / wa, (y - ya) / ha, xp.log(w / wa), xp.log(h / ha)], axis=-1)
    return d / xp.asarray(stds, dtype=d.dtype)


def decode_plus_one(deltas, anchors, stds=(1.0, 1.0, 1.0, 1.0), xp=np):
    """py-faster-rcnn's ``bbox_transform_inv`` (the authors' ``rpn/bbox_transform.py``).

    ``d = deltas * stds``; ``w = x2 - x1 + 1``, ``cx = x1 + 0.5 w`` (likewise h, cy);
    ``cx' = dx w + cx``, ``w' = exp(dw) w`` (no clamp on dw, dh); output
    ``[cx' - 0.5 w', cy' - 0.5 h', cx' + 0.5 w', cy' + 0.5 h']``. So zero deltas map
    ``[x1, y1, x2, y2]`` to ``[x1, y1, x2 + 1, y2 + 1]``. (The authors add BBOX_NORMALIZE_MEANS,
    all 0, after the stds: omitted.)

    Args: deltas: (..., 4) (dx, dy, dw, dh); anchors: (..., 4) x1y1x2y2 (broadcastable);
    stds: 4 floats. Returns (..., 4) x1y1x2y2.
    """
    d = deltas * xp.asarray(stds, dtype=deltas.dtype)
    wa = anchors[..., 2] - anchors[..., 0] + 1.0
    ha = anchors[..., 3] - anchors[..., 1] + 1.0
    xa = anchors[..., 0] + 0.5 * wa
    ya = anchors[..., 1] + 0.5 * ha
    x = d[..., 0] * wa + xa
    y = d[..., 1] * ha + ya
    w = xp.exp(d[..., 2]) * wa
    h = xp.exp(d[..., 3]) * ha
    return xp.stack([x - 0.5 * w, y - 0.5 * h, x + 0.5 * w, y + 0.5 * h], axis=-1)


def clip_to_image_plus_one(boxes, height, width, xp=np):
    """Clip x1y1x2y2 boxes (..., 4) to ``[0, width - 1] x [0, height - 1]`` (the authors'
    ``clip_boxes``: each coordinate clamped to the last pixel index).

    ``height``/``width``: scalars or arrays broadcastable to ``boxes[..., 0]`` (the valid image
    size, as :func:`clip_to_image`).
    """
    x1 = xp.clip(boxes[..., 0], 0.0, width - 1.0)
    y1 = xp.clip(boxes[..., 1], 0.0, height - 1.0)
    x2 = xp.clip(boxes[..., 2], 0.0, width - 1.0)
    y2 = xp.clip(boxes[..., 3], 0.0, height - 1.0)
    return xp.stack([x1, y1, x2, y2], axis=-1)


# --- the convention object -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BoxConvention:
    """One box arithmetic: sizes, areas, IoU, regression deltas and clipping.

    ``inclusive`` False is the continuous convention of this module's docstring (width
    ``x2 - x1``, clipping to ``[0, W]``, decode clamps dw, dh at :data:`BBOX_XFORM_CLIP`);
    True is py-faster-rcnn's inclusive pixel indices (width ``x2 - x1 + 1``, clipping to
    ``[0, W - 1]``, no clamp; the ``*_plus_one`` functions). Frozen and hashable, so it is a
    static jit argument and a Flax module field. Build it from the config key
    ``model.box_convention`` with :meth:`named`. Every method takes ``xp`` (NumPy or jax.numpy)
    and works on arbitrary leading dimensions.
    """

    name: str
    inclusive: bool

    @staticmethod
    def named(name: str) -> BoxConvention:
        """The convention of ``model.box_convention``: "continuous" or "py_faster_rcnn"."""
        for c in (CONTINUOUS, PY_FASTER_RCNN):
            if c.name == name:
                return c
        raise ValueError(f"box convention must be 'continuous' or 'py_faster_rcnn', got {name!r}")

    def width(self, boxes):
        """(..., 4) -> (...,) ``x2 - x1`` (``+ 1`` when inclusive), not floored."""
        w = boxes[..., 2] - boxes[..., 0]
        return w + 1.0 if self.inclusive else w

    def height(self, boxes):
        """(..., 4) -> (...,) ``y2 - y1`` (``+ 1`` when inclusive), not floored."""
        h = boxes[..., 3] - boxes[..., 1]
        return h + 1.0 if self.inclusive else h

    def area(self, boxes, xp=np):
        """(..., 4) -> (...,) width * height, each side floored at 0 (:func:`area`,
        :func:`area_plus_one`)."""
        return _area(boxes, xp, self.inclusive)

    def pairwise_iou(self, boxes_a, boxes_b, valid_a=None, valid_b=None, xp=np):
        """(..., N, 4), (..., M, 4), optional valid masks -> (..., N, M) IoU, 0 for pairs with
        an invalid box (:func:`pairwise_iou`, :func:`pairwise_iou_plus_one`)."""
        return _pairwise_iou(boxes_a, boxes_b, valid_a, valid_b, xp, self.inclusive)

    def encode(self, boxes, anchors, stds=(1.0, 1.0, 1.0, 1.0), xp=np):
        """Regression deltas (..., 4) of boxes relative to anchors (:func:`encode`,
        :func:`encode_plus_one`)."""
        fn = encode_plus_one if self.inclusive else encode
        return fn(boxes, anchors, stds, xp=xp)

    def decode(self, deltas, anchors, stds=(1.0, 1.0, 1.0, 1.0), xp=np):
        """The inverse of :meth:`encode`: (..., 4) deltas on (..., 4) anchors -> x1y1x2y2
        (:func:`decode`, :func:`decode_plus_one`)."""
        if self.inclusive:
            return decode_plus_one(deltas, anchors, stds, xp=xp)
        return decode(deltas, anchors, stds, xp=xp)

    def clip(self, boxes, height, width, xp=np):
        """Boxes (..., 4) clipped to the image ``(height, width)`` (scalars or broadcastable
        arrays; :func:`clip_to_image`, :func:`clip_to_image_plus_one`)."""
        fn = clip_to_image_plus_one if self.inclusive else clip_to_image
        return fn(boxes, height, width, xp=xp)

    def ends_inside(self, end, limit, xp=np):
        """Whether a box's far edge ``end`` (x2 or y2) lies inside ``limit`` (the image size
        plus any border): ``end <= limit``, or ``end < limit`` for inclusive indices
        (py-faster-rcnn's ``anchor_target_layer``)."""
        return xp.less(end, limit) if self.inclusive else xp.less_equal(end, limit)


CONTINUOUS = BoxConvention("continuous", inclusive=False)
PY_FASTER_RCNN = BoxConvention("py_faster_rcnn", inclusive=True)
