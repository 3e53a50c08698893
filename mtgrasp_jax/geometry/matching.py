"""Matching detections to ground-truth objects: one function per rule.

The first two rules pair a detection only with a GT object of its own class; all take the IoU
matrix the caller computed (``boxes.pairwise_iou`` with the caller's box convention,
``evaluation.protocol.box_iou`` for a protocol), so they hold no box convention of their own.

* :func:`best_iou_match`, **many-to-one**: each valid detection takes the valid same-class GT
  with the highest IoU (the first of ties) when that IoU is ``>= iou_threshold`` (and > 0);
  several detections may take the same GT. The online relation pairs' matching
  (``reasoning.relation.relation_targets_for_detections``).
* :func:`max_iou_any_class_match`, **many-to-one, any class, no threshold** (the authors'
  online relation pairs, ``model.relation.online_match = "max_iou_any_class"``): each valid
  detection takes the valid GT of any class with the highest IoU (the first of ties), whatever
  that IoU, 0 included (a detection overlapping nothing takes the first valid GT), as long as
  the image has a valid GT.
* :func:`greedy_one_to_one_match`, **greedy one-to-one**: the detections, in the order given
  (by score), each take the not-yet-taken valid same-class GT with the highest IoU when that
  IoU is ``> iou_threshold``; of GTs at the same IoU the first (``ties="first"``) or the last
  (``ties="last"``, the authors' evaluation). The evaluation's matching
  (``evaluation.relations.match_detections``) and the duplicate head's targets
  (``perception.dedup.duplicate_targets``).

Shapes: ``iou`` (..., D, M) for D detections and M GT objects, any leading (batch) axes;
classes and valid masks (..., D) and (..., M); a mask of None counts every entry valid. Like
the rest of ``geometry/`` both run on NumPy (``xp=np``, the default) and inside jitted code
(``xp=jax.numpy``; the greedy rule then runs as a ``lax.fori_loop``, JAX imported only there).
"""

from __future__ import annotations

import numpy as np


def _allowed(iou, det_classes, gt_classes, det_valid, gt_valid, xp):
    """(..., D, M) bool: same class, both valid (a mask of None: all valid)."""
    ok = xp.asarray(det_classes)[..., :, None] == xp.asarray(gt_classes)[..., None, :]
    if det_valid is not None:
        ok = ok & xp.asarray(det_valid, bool)[..., :, None]
    if gt_valid is not None:
        ok = ok & xp.asarray(gt_valid, bool)[..., None, :]
    return ok


def best_iou_match(iou, det_classes, gt_classes, det_valid=None, gt_valid=None,
                   iou_threshold=0.5, xp=np):
    """Many-to-one matching (module docstring).

    Args: iou (..., D, M) float; det_classes (..., D); gt_classes (..., M); det_valid (..., D)
      and gt_valid (..., M) bool or None; iou_threshold: the lowest IoU that matches.
    Returns:
      matched_gt: (..., D) int32, the slot of the detection's best same-class valid GT (0 when
        it has none; read it where ``matched``);
      matched: (..., D) bool, the detection is valid and that GT's IoU is ``>= iou_threshold``
        and > 0.
    """
    iou = xp.asarray(iou)
    if iou.shape[-1] == 0:
        return (xp.zeros(iou.shape[:-1], xp.int32), xp.zeros(iou.shape[:-1], bool))
    ok = _allowed(iou, det_classes, gt_classes, None, gt_valid, xp)
    iou = xp.where(ok, iou, 0.0)
    best = xp.max(iou, axis=-1)
    matched_gt = xp.argmax(iou, axis=-1).astype(xp.int32)
    matched = (best >= iou_threshold) & (best > 0)
    if det_valid is not None:
        matched = xp.asarray(det_valid, bool) & matched
    return matched_gt, matched


def max_iou_any_class_match(iou, det_valid=None, gt_valid=None, xp=np):
    """Many-to-one matching to the max-IoU GT of any class, without a threshold (module
    docstring).

    Args: iou (..., D, M) float (>= 0); det_valid (..., D) and gt_valid (..., M) bool or None.
    Returns:
      matched_gt: (..., D) int32, the slot of the detection's highest-IoU valid GT, the first
        of ties (0 when it has none; read it where ``matched``);
      matched: (..., D) bool, the detection is valid and the image has a valid GT.
    """
    iou = xp.asarray(iou)
    lead = iou.shape[:-1]
    if iou.shape[-1] == 0:
        return xp.zeros(lead, xp.int32), xp.zeros(lead, bool)
    gv = (xp.ones(iou.shape[:-2] + iou.shape[-1:], bool) if gt_valid is None
          else xp.asarray(gt_valid, bool))
    iou = xp.where(gv[..., None, :], iou, -1.0)
    matched_gt = xp.argmax(iou, axis=-1).astype(xp.int32)
    matched = xp.broadcast_to(xp.any(gv, axis=-1)[..., None], lead)
    if det_valid is not None:
        matched = xp.asarray(det_valid, bool) & matched
    return matched_gt, matched


def greedy_one_to_one_match(iou, det_classes, gt_classes, det_valid=None, gt_valid=None,
                            iou_threshold=0.5, ties: str = "first", xp=np):
    """Greedy one-to-one matching in the given detection order (module docstring).

    Args: iou (..., D, M) float; det_classes (..., D); gt_classes (..., M); det_valid (..., D)
      and gt_valid (..., M) bool or None; iou_threshold: a match needs an IoU above it;
      ties: ``"first"`` or ``"last"``, which of equally good free GTs a detection takes.
    Returns: (..., D) int32, the GT slot each detection took, or -1.
    """
    if ties not in ("first", "last"):
        raise ValueError(f"ties must be 'first' or 'last', got {ties!r}")
    iou = xp.asarray(iou)
    ok = _allowed(iou, det_classes, gt_classes, det_valid, gt_valid, xp)
    iou = xp.where(ok, iou, -1.0)
    lead, (d, m) = iou.shape[:-2], iou.shape[-2:]
    if m == 0 or d == 0:
        return xp.full(lead + (d,), -1, xp.int32)
    flat = iou.reshape((-1, d, m))
    if xp is np:
        out = np.stack([_greedy_numpy(one, iou_threshold, ties) for one in flat])
    else:
        out = _greedy_jax(flat, iou_threshold, ties)
    return out.reshape(lead + (d,)).astype(xp.int32)


def _greedy_numpy(iou, iou_threshold, ties):
    """One image: iou (D, M), -1 where not allowed -> (D,) int32."""
    taken = np.zeros(iou.shape[1], bool)
    out = np.full(iou.shape[0], -1, np.int32)
    for i in range(iou.shape[0]):
        row = np.where(taken, -1.0, iou[i])
        j = len(row) - 1 - int(np.argmax(row[::-1])) if ties == "last" else int(np.argmax(row))
        if row[j] > iou_threshold:
            out[i] = j
            taken[j] = True
    return out


def _greedy_jax(iou, iou_threshold, ties):
    """A batch: iou (B, D, M), -1 where not allowed -> (B, D) int32, in a ``lax.fori_loop``."""
    import jax
    import jax.numpy as jnp

    d, m = iou.shape[1:]

    def one(iou_img):
        def body(i, carry):
            taken, out = carry
            row = jnp.where(taken, -1.0, iou_img[i])
            j = m - 1 - jnp.argmax(row[::-1]) if ties == "last" else jnp.argmax(row)
            hit = row[j] > iou_threshold
            taken = taken.at[j].set(taken[j] | hit)
            return taken, out.at[i].set(jnp.where(hit, j, -1))

        init = (jnp.zeros(m, bool), jnp.full((d,), -1, jnp.int32))
        return jax.lax.fori_loop(0, d, body, init)[1]

    return jax.vmap(one)(iou).astype(jnp.int32)
