"""Greedy non-maximum suppression with static output shapes.

Boxes are ``(x1, y1, x2, y2)`` in continuous 0-based pixels (``mtgrasp_jax.geometry.boxes``), IoU
without "+1". A box is suppressed by a kept, higher-scored box when their IoU is ``>
iou_threshold`` (torchvision's rule). Among equal scores the lower input index ranks first.

Outputs have a fixed size ``max_output`` and come with a valid mask; padding slots hold index 0
(so gathers with them stay in bounds) and ``valid = False``. Kept boxes are in descending score
order. Everything is jit-compatible and works under ``jax.vmap`` (e.g. proposals per image).

Two implementations (see ``benchmarks/ops.py`` for the timings that chose the default):

* ``"greedy"``: up to ``max_output`` rounds of "take the best remaining box, drop every remaining
  box that overlaps it", a ``while_loop`` that stops once nothing remains; O(max_output * K).
* ``"matrix"``: the full (K, K) IoU matrix and a ``fori_loop`` over the K sorted boxes building a
  keep mask; O(K^2) memory and K sequential steps.

``"greedy"`` is the default everywhere: on the shared 2-core CPU it took 7-13 ms for 6000 -> 300
(``"matrix"``: 55-130 ms), 0.2-0.3 ms for 300 -> 100 (``"matrix"``: 0.4 ms) and 5-13 ms for
class-wise 300 RoIs x 32 classes -> 100 (``"matrix"``: 170-350 ms on its 9300 x 9300 matrix).

``convention=PY_FASTER_RCNN`` (both methods, :func:`nms` and :func:`class_wise_nms`; a
``geometry.boxes.BoxConvention``) measures IoU with py-faster-rcnn's inclusive "+1" sizes
instead (``geometry.boxes.pairwise_iou_plus_one``, the authors' CUDA NMS kernel's devIoU), with
the same ``> iou_threshold`` rule; the default, ``CONTINUOUS``, is the "no +1" IoU above.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mtgrasp_jax.geometry.boxes import CONTINUOUS, BoxConvention


def _top_candidates(scores, valid, k):
    """Indices of the ``k`` best valid entries of ``scores`` (N,), best first, ties by index."""
    neg_inf = jnp.asarray(-jnp.inf, scores.dtype)
    keyed = jnp.where(valid, scores, neg_inf)
    _, order = jax.lax.top_k(keyed, k)  # stable: equal values keep index order
    return order, valid[order]


def _greedy_sorted(boxes, active, iou_threshold, max_output, groups=None,
                   convention: BoxConvention = CONTINUOUS):
    """Greedy NMS on boxes already sorted by descending score.

    Args:
      boxes: (K, 4) x1y1x2y2, best first. active: (K,) bool, candidates still eligible.
      groups: optional (K,) int; boxes only suppress boxes of the same group (class-wise NMS).
      convention: static ``BoxConvention`` of the IoU (module docstring).
    Returns:
      (max_output,) int32 positions into the K sorted boxes (0 where padded), (max_output,) bool.
    """
    k = boxes.shape[0]
    positions = jnp.arange(k)

    def cond(state):
        i, active, _, _ = state
        return (i < max_output) & jnp.any(active)

    def body(state):
        i, active, out_pos, out_valid = state
        j = jnp.argmax(active)  # first (= best) remaining box
        iou = convention.pairwise_iou(boxes[j][None], boxes, xp=jnp)[0]
        suppress = iou > iou_threshold
        if groups is not None:
            suppress = suppress & (groups == groups[j])
        active = active & ~suppress & (positions != j)
        return i + 1, active, out_pos.at[i].set(j.astype(jnp.int32)), out_valid.at[i].set(True)

    init = (jnp.int32(0), active, jnp.zeros((max_output,), jnp.int32),
            jnp.zeros((max_output,), bool))
    _, _, out_pos, out_valid = jax.lax.while_loop(cond, body, init)
    return out_pos, out_valid


def _matrix_sorted(boxes, active, iou_threshold, max_output, groups=None,
                   convention: BoxConvention = CONTINUOUS):
    """Same contract as :func:`_greedy_sorted`, via the full IoU matrix and a keep mask."""
    k = boxes.shape[0]
    overlap = convention.pairwise_iou(boxes, boxes, xp=jnp) > iou_threshold
    if groups is not None:
        overlap = overlap & (groups[:, None] == groups[None, :])
    positions = jnp.arange(k)

    def body(i, keep):
        suppressed = jnp.any(keep & overlap[i] & (positions < i))  # overlap is symmetric
        return keep.at[i].set(active[i] & ~suppressed)

    keep = jax.lax.fori_loop(0, k, body, jnp.zeros((k,), bool))
    n = min(max_output, k)
    (pos,) = jnp.nonzero(keep, size=n, fill_value=0)
    out_valid = jnp.arange(n) < jnp.sum(keep)
    if n < max_output:
        pos = jnp.pad(pos, (0, max_output - n))
        out_valid = jnp.pad(out_valid, (0, max_output - n))
    return pos.astype(jnp.int32), out_valid


_IMPLS = {"greedy": _greedy_sorted, "matrix": _matrix_sorted}


def nms(boxes, scores, iou_threshold, max_output, valid=None, pre_nms_top_k=None,
        method="greedy", convention: BoxConvention = CONTINUOUS):
    """Greedy NMS with a fixed-size, padded output.

    Args:
      boxes: (N, 4) x1y1x2y2.
      scores: (N,) float; higher is better.
      iou_threshold: float (may be traced); boxes with IoU ``> iou_threshold`` to a kept,
        higher-scored box are suppressed.
      max_output: static int, size of the output.
      valid: optional (N,) bool; invalid (padding) boxes are never selected and suppress nothing.
      pre_nms_top_k: optional static int; only the ``pre_nms_top_k`` best valid boxes enter NMS
        (e.g. 6000 of the RPN's anchors). ``None``: all N.
      method: ``"greedy"`` or ``"matrix"`` (same results; see the module docstring).
      convention: static ``geometry.boxes.BoxConvention`` of the IoU: ``PY_FASTER_RCNN``,
        py-faster-rcnn's "+1" sizes (the authors' NMS); ``CONTINUOUS`` (default), no "+1".
    Returns:
      keep_idx: (max_output,) int32 indices into the N input boxes, descending score; 0 in
        padding slots.
      keep_valid: (max_output,) bool, True for the first ``number kept`` slots.
    """
    n = boxes.shape[0]
    if valid is None:
        valid = jnp.ones((n,), bool)
    k = n if pre_nms_top_k is None else min(pre_nms_top_k, n)
    order, cand_valid = _top_candidates(scores, valid, k)
    pos, keep_valid = _IMPLS[method](boxes[order], cand_valid, iou_threshold, max_output,
                                     convention=convention)
    keep_idx = jnp.where(keep_valid, order[pos], 0).astype(jnp.int32)
    return keep_idx, keep_valid


def class_wise_nms(boxes, scores, iou_threshold, max_output, score_threshold, valid=None,
                   method="greedy", convention: BoxConvention = CONTINUOUS):
    """Per-class NMS for detector post-processing; the ``max_output`` best over all classes.

    Candidates are the (row n, class c) pairs with ``c >= 1`` (class 0 is background and never
    output), ``valid[n]`` and ``scores[n, c] > score_threshold``. NMS runs independently per
    class: a candidate is only suppressed by a kept candidate of the same class (done with a
    class-equality mask inside one greedy pass, which is exactly per-class NMS followed by a
    merge by score, without the precision loss of offsetting boxes by class).

    Args:
      boxes: (N, C, 4) class-specific x1y1x2y2 boxes (column 0, background, is ignored).
      scores: (N, C) class probabilities.
      iou_threshold: float, suppression when IoU ``> iou_threshold``.
      max_output: static int, number of output detections.
      score_threshold: float, candidates need ``score > score_threshold``.
      valid: optional (N,) bool mask over the rows (padded RoIs).
      method: ``"greedy"`` or ``"matrix"``.
      convention: static ``BoxConvention`` of the IoU (as :func:`nms`).
    All ``N * (C - 1)`` candidates enter NMS.
    Returns:
      keep_idx: (max_output,) int32 row index into N (0 in padding slots).
      keep_class: (max_output,) int32 class in ``[1, C)`` (0 in padding slots).
      keep_score: (max_output,) float score (0 in padding slots).
      keep_valid: (max_output,) bool. Slots are in descending score order.
    """
    n, c, _ = boxes.shape
    if valid is None:
        valid = jnp.ones((n,), bool)
    flat_boxes = boxes[:, 1:].reshape(n * (c - 1), 4)
    flat_scores = scores[:, 1:].reshape(n * (c - 1))
    flat_valid = (valid[:, None] & (scores[:, 1:] > score_threshold)).reshape(n * (c - 1))
    flat_class = jnp.broadcast_to(jnp.arange(1, c, dtype=jnp.int32), (n, c - 1)).reshape(-1)
    m = n * (c - 1)
    order, cand_valid = _top_candidates(flat_scores, flat_valid, m)
    cand_class = flat_class[order]
    pos, keep_valid = _IMPLS[method](flat_boxes[order], cand_valid, iou_threshold, max_output,
                                     groups=cand_class, convention=convention)
    flat_idx = order[pos]
    keep_idx = jnp.where(keep_valid, flat_idx // (c - 1), 0).astype(jnp.int32)
    keep_class = jnp.where(keep_valid, cand_class[pos], 0).astype(jnp.int32)
    keep_score = jnp.where(keep_valid, flat_scores[flat_idx], 0.0)
    return keep_idx, keep_class, keep_score, keep_valid
