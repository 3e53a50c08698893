"""Losses of the detection, grasp and relation heads (Faster R-CNN, paper Eq. 2-5).

All take padded, batched arrays with explicit masks, are jit-compatible and finite on all-padding
inputs: every normalisation divides by ``max(count, 1)``, so an empty set gives a loss of 0.

Smooth-L1 and ``beta``: ``smooth_l1(x, beta) = 0.5 x^2 / beta`` for ``|x| < beta`` and
``|x| - 0.5 beta`` otherwise. py-faster-rcnn writes the same function with ``sigma``:
``beta = 1 / sigma^2``; its RPN uses sigma = 3 (``beta = 1/9``, the default of
:func:`rpn_loss`), its detection head sigma = 1 (``beta = 1``).

Grasp scores: the last axis of the grasp logits is (not graspable, graspable), so the class of a
positive anchor is ``GRASPABLE = 1``, matching the 0/1 label of the positive mask.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

NOT_GRASPABLE = 0
GRASPABLE = 1


def smooth_l1(x, beta=1.0):
    """Elementwise smooth-L1 (Huber with slope 1); ``beta = 0`` gives L1. See module docstring."""
    ax = jnp.abs(x)
    if beta <= 0:
        return ax
    return jnp.where(ax < beta, 0.5 * x * x / beta, ax - 0.5 * beta)


def _ce(logits, labels):
    """Softmax cross-entropy per element: logits (..., C), int labels (...) -> (...)."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    lab = jnp.clip(labels.astype(jnp.int32), 0, logits.shape[-1] - 1)
    return -jnp.take_along_axis(logp, lab[..., None], axis=-1)[..., 0]


def _bce(logits, labels):
    """Sigmoid binary cross-entropy per element, stable: softplus(x) - y x."""
    x = logits.astype(jnp.float32)
    return jnp.logaddexp(0.0, x) - labels.astype(jnp.float32) * x


def _safe_div(num, count):
    return num / jnp.maximum(count.astype(jnp.float32), 1.0)


def rpn_loss(cls_logits, box_deltas, targets, beta=1.0 / 9.0):
    """RPN objectness and box loss.

    Args:
      cls_logits: (B, A) objectness logits (sigmoid cross-entropy) or (B, A, 2) logits
        (background, foreground) (2-way softmax).
      box_deltas: (B, A, 4) predicted deltas (same stds as the targets).
      targets: dict of ``targets.rpn_targets``: ``labels`` (B, A) in {1, 0, -1}, ``deltas``
        (B, A, 4).
      beta: smooth-L1 beta (1/9 = py-faster-rcnn's sigma 3).
    Returns:
      cls_loss: mean cross-entropy over the sampled anchors (label >= 0) of the whole batch;
      box_loss: smooth-L1 summed over the 4 coordinates of the positive anchors, divided by the
        number of sampled anchors (py-faster-rcnn's outside weights 1 / num_examples).
    """
    labels = targets["labels"]
    sampled = labels >= 0
    fg = labels == 1
    n = jnp.sum(sampled)
    if cls_logits.ndim == labels.ndim:
        ce = _bce(cls_logits, fg)
    else:
        ce = _ce(cls_logits, fg.astype(jnp.int32))
    cls_loss = _safe_div(jnp.sum(jnp.where(sampled, ce, 0.0)), n)
    reg = jnp.sum(smooth_l1(box_deltas.astype(jnp.float32) - targets["deltas"], beta), axis=-1)
    box_loss = _safe_div(jnp.sum(jnp.where(fg, reg, 0.0)), n)
    return cls_loss, box_loss


def rcnn_loss(cls_logits, box_deltas, targets, beta=1.0, sigmoid: bool = False):
    """Detection head loss.

    Args:
      cls_logits: (B, R, C) class logits, class 0 = background.
      box_deltas: (B, R, C, 4) class-specific deltas (or (B, R, 4) class-agnostic).
      targets: dict of ``targets.roi_targets``: ``labels`` (B, R), ``box_targets`` (B, R, 4),
        ``roi_valid`` (B, R), ``is_fg`` (B, R).
    Returns:
      cls_loss: mean cross-entropy over the valid RoIs;
      box_loss: smooth-L1 of the GT class's deltas, summed over coordinates, on the foreground
        RoIs, divided by the number of valid RoIs.
    With ``sigmoid`` (``roi.cls_loss = "sigmoid"``; needs the ``class_labels`` and
    ``class_box_targets`` of ``roi_targets(..., num_classes=C)`` and class-specific deltas):
      cls_loss: sigmoid cross-entropy of each foreground class's logit (columns 1..C-1; the
        background column is not trained) against ``class_labels``, summed over the classes,
        divided by the number of valid RoIs;
      box_loss: the smooth-L1 above for every (RoI, class) with a class label, against that
        class's GT, divided by the number of valid RoIs.
    """
    labels = targets["labels"]
    valid = targets["roi_valid"]
    fg = targets["is_fg"] & valid
    n = jnp.sum(valid)
    if sigmoid:
        pos = targets["class_labels"][..., 1:] & valid[..., None]
        bce = jnp.sum(_bce(cls_logits[..., 1:], pos), axis=-1)
        cls_loss = _safe_div(jnp.sum(jnp.where(valid, bce, 0.0)), n)
        reg = jnp.sum(smooth_l1(box_deltas[:, :, 1:].astype(jnp.float32)
                                - targets["class_box_targets"][:, :, 1:], beta), -1)
        box_loss = _safe_div(jnp.sum(jnp.where(pos, reg, 0.0)), n)
        return cls_loss, box_loss
    ce = _ce(cls_logits, labels)
    cls_loss = _safe_div(jnp.sum(jnp.where(valid, ce, 0.0)), n)
    if box_deltas.ndim == 4:
        lab = jnp.clip(labels, 0, box_deltas.shape[2] - 1)
        box_deltas = jnp.take_along_axis(box_deltas, lab[:, :, None, None], axis=2)[:, :, 0]
    reg = jnp.sum(smooth_l1(box_deltas.astype(jnp.float32) - targets["box_targets"], beta), -1)
    box_loss = _safe_div(jnp.sum(jnp.where(fg, reg, 0.0)), n)
    return cls_loss, box_loss


def hard_negative_mask(neg_loss, candidate, num_keep):
    """Keep the ``num_keep`` highest-loss candidates (static shape, ranking by ``argsort``).

    Args:
      neg_loss: (...) loss of every element (ranked after ``stop_gradient``).
      candidate: (...) bool, the elements that may be chosen.
      num_keep: scalar int (may be traced); at most ``candidate.sum()`` are kept.
    Returns:
      (...) bool mask of the chosen elements. Ties are broken by flattened position.
    """
    flat = jnp.where(candidate, jax.lax.stop_gradient(neg_loss), -jnp.inf).reshape(-1)
    order = jnp.argsort(-flat, stable=True)
    rank = jnp.zeros(flat.shape, jnp.int32).at[order].set(jnp.arange(flat.shape[0],
                                                                     dtype=jnp.int32))
    keep = (rank < num_keep).reshape(candidate.shape)
    return keep & candidate


def grasp_loss(cls_logits, deltas, positive, target_deltas, roi_valid_fg, neg_ratio=3,
               beta=1.0):
    """Grasp head loss with online hard negative mining (paper Eq. 4-5).

    Args:
      cls_logits: (B, F, K, 2) logits (not graspable, graspable) per oriented anchor.
      deltas: (B, F, K, 5) predicted Eq. 1 deltas; target_deltas: (B, F, K, 5)
        (``targets.grasp_targets``); positive: (B, F, K) bool.
      roi_valid_fg: (B, F) bool, the RoI slot holds a foreground RoI (only those anchors count).
      neg_ratio: negatives per positive (3).
    Returns:
      cls_loss: cross-entropy over the P positives (label graspable) and the
        ``min(neg_ratio * P, #candidates)`` hardest negatives (label not graspable), divided by
        their number; P counts positives over the whole batch; negatives are the non-positive
        anchors of foreground RoIs, ranked by their own (not-graspable) cross-entropy, i.e. the
        ones most confidently called graspable;
      reg_loss: smooth-L1 summed over the 5 coordinates of the positives, divided by P.
      Both are 0 when P = 0.
    """
    roi_ok = jnp.asarray(roi_valid_fg, bool)[:, :, None]
    pos = jnp.asarray(positive, bool) & roi_ok
    cand = roi_ok & ~pos
    n_pos = jnp.sum(pos.astype(jnp.int32))
    ce_pos = _ce(cls_logits, jnp.full(pos.shape, GRASPABLE, jnp.int32))
    ce_neg = _ce(cls_logits, jnp.full(pos.shape, NOT_GRASPABLE, jnp.int32))
    hard = hard_negative_mask(ce_neg, cand, neg_ratio * n_pos)
    n_neg = jnp.sum(hard.astype(jnp.int32))
    cls_sum = jnp.sum(jnp.where(pos, ce_pos, 0.0)) + jnp.sum(jnp.where(hard, ce_neg, 0.0))
    cls_loss = _safe_div(cls_sum, n_pos + n_neg)
    reg = jnp.sum(smooth_l1(deltas.astype(jnp.float32) - target_deltas, beta), axis=-1)
    reg_loss = _safe_div(jnp.sum(jnp.where(pos, reg, 0.0)), n_pos)
    return cls_loss, reg_loss


def relation_loss(logits, labels, pair_valid):
    """Mean cross-entropy over the valid ordered pairs (0 when there are none).

    Args: logits: (B, D, D, 3) (``labels`` ids PARENT, CHILD, NONE); labels: (B, D, D) int32;
      pair_valid: (B, D, D) bool.
    """
    ce = _ce(logits, labels)
    return _safe_div(jnp.sum(jnp.where(pair_valid, ce, 0.0)), jnp.sum(pair_valid))


def duplicate_loss(logits, labels, pair_valid):
    """``model.dedup``: mean binary cross-entropy over the valid detection pairs (0 when there
    are none). logits (B, K, K); labels, pair_valid (B, K, K) bool."""
    ce = _bce(logits, labels.astype(jnp.float32))
    return _safe_div(jnp.sum(jnp.where(pair_valid, ce, 0.0)), jnp.sum(pair_valid))


def object_mask_loss(logits, targets, valid):
    """``model.mask``: binary cross-entropy with the soft targets of
    ``targets.object_mask_targets``, averaged over the cells and both channels of the valid
    slots (0 when there are none). logits, targets (B, D, S, S, 2); valid (B, D) bool."""
    ce = jnp.mean(_bce(logits, targets), axis=(2, 3, 4))
    return _safe_div(jnp.sum(jnp.where(valid, ce, 0.0)), jnp.sum(valid))


def semantic_loss(logits, labels, valid):
    """``model.semantic``: mean softmax cross-entropy over the valid cells (0 when there are
    none). logits (B, h, w, C); labels (B, h, w) int32; valid (B, h, w) bool
    (``targets.semantic_targets``)."""
    ce = _ce(logits, labels)
    return _safe_div(jnp.sum(jnp.where(valid, ce, 0.0)), jnp.sum(valid))
