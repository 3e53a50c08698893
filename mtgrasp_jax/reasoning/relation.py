"""The OP2L relation head (the paper's reasoning part): ordered object pairs, targets, loss.

For D object slots the head scores every ordered pair (i, j), i != j (``ordered_pairs``:
row-major, P = D (D - 1)), from three feature vectors: o1's, o2's and their union box's
(``MultiTaskNet.relation_outputs`` composes them). Labels are ``labels`` ids, for (o1, o2):
PARENT (o2 lies on o1), CHILD (o1 lies on o2), NONE (``docs/conventions.md``).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.geometry import boxes as box_ops
from mtgrasp_jax.labels import MIRROR_INDEX, NONE, NUM_RELATIONS
from mtgrasp_jax.model.batch_norm import MaskedBatchNorm
from mtgrasp_jax.ops.loss_terms import safe_div, softmax_cross_entropy

_normal = nn.initializers.normal


def ordered_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Static index arrays (first, second) of all ordered pairs (i, j), i != j, of n slots."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    keep = i != j
    return i[keep].astype(np.int32), j[keep].astype(np.int32)


def pairs_to_matrix(values, n: int, fill=0.0):
    """(B, n(n-1), ...) values on ``ordered_pairs(n)`` -> (B, n, n, ...) with ``fill`` on the
    diagonal."""
    pi, pj = ordered_pairs(n)
    shape = values.shape[:1] + (n, n) + values.shape[2:]
    out = jnp.full(shape, fill, values.dtype)
    return out.at[:, pi, pj].set(values)


MLP_NORMS = ("none", "batch_norm")   # model.relation.mlp_norm


class RelationHead(nn.Module):
    """OP2L classifier: concatenated (o1, o2, union) features (..., 3*F) -> MLP -> (..., 3)
    logits.

    ``norm = "none"``: fc -> ReLU per hidden layer, He-initialised (with N(0, 0.01) hidden
    layers, as for a final classifier, and no normalisation, the gradient reaching the o1 / o2 /
    union branches shrinks by about 0.01 * sqrt(width) per layer, and the branches hardly learn).
    ``norm = "batch_norm"`` (the authors'): fc -> BatchNorm1d -> ReLU, N(0, 0.01) fc layers
    (the BatchNorm undoes their scale); the BatchNorm (``MaskedBatchNorm``) trains on the valid
    pairs' statistics (``valid``, the pair mask, shaped like the features without their last
    axis) when ``train``. The last layer is N(0, 0.01) either way; biases start at 0.
    """

    hidden: Sequence[int] = (2048, 2048)
    norm: str = "none"

    @nn.compact
    def __call__(self, f1, f2, fu, valid=None, train: bool = False):
        x = jnp.concatenate([f1, f2, fu], axis=-1).astype(jnp.float32)
        init = _normal(0.01) if self.norm == "batch_norm" else nn.initializers.he_normal()
        for i, h in enumerate(self.hidden):
            x = nn.Dense(h, kernel_init=init, name=f"fc{i}")(x)
            if self.norm == "batch_norm":
                x = MaskedBatchNorm(name=f"bn{i}")(x, valid, train)
            x = nn.relu(x)
        return nn.Dense(NUM_RELATIONS, kernel_init=_normal(0.01), name="cls")(x)


# --------------------------------------------------------------------------------------------
# targets


def relation_targets(gt_relations, gt_valid):
    """Relation labels of all ordered pairs of GT objects.

    Args:
      gt_relations: (B, M, M) int32 ``labels`` ids (PARENT, CHILD, NONE) of the pair (i, j).
      gt_valid: (B, M) bool.
    Returns:
      labels: (B, M, M) int32 (NONE on invalid pairs);
      pair_valid: (B, M, M) bool ``valid[i] & valid[j] & (i != j)``.
    """
    v = jnp.asarray(gt_valid, bool)
    m = v.shape[-1]
    pair_valid = v[:, :, None] & v[:, None, :] & ~jnp.eye(m, dtype=bool)[None]
    labels = jnp.where(pair_valid, jnp.asarray(gt_relations, jnp.int32), NONE)
    return labels.astype(jnp.int32), pair_valid


def match_detections(det_boxes, det_classes, det_valid, gt_boxes, gt_classes, gt_valid,
                     iou_threshold=0.5):
    """Match each detection to its max-IoU GT of the same class.

    Args: det_boxes: (B, D, 4); det_classes: (B, D) int32; det_valid: (B, D) bool; gt_boxes:
      (B, M, 4); gt_classes: (B, M); gt_valid: (B, M).
    Returns: matched_gt (B, D) int32 GT slot; matched (B, D) bool, the detection is valid and its
      best same-class IoU is ``>= iou_threshold``. Several detections may match the same GT.
    """
    iou = box_ops.pairwise_iou(jnp.asarray(det_boxes, jnp.float32),
                               jnp.asarray(gt_boxes, jnp.float32),
                               jnp.asarray(det_valid, bool), jnp.asarray(gt_valid, bool), xp=jnp)
    same = jnp.asarray(det_classes)[:, :, None] == jnp.asarray(gt_classes)[:, None, :]
    iou = jnp.where(same, iou, 0.0)
    best = jnp.max(iou, axis=-1)
    matched_gt = jnp.argmax(iou, axis=-1).astype(jnp.int32)
    matched = jnp.asarray(det_valid, bool) & (best >= iou_threshold) & (best > 0)
    return matched_gt, matched


def relation_targets_for_detections(det_boxes, det_classes, det_valid, gt_boxes, gt_classes,
                                    gt_valid, gt_relations, iou_threshold=0.5):
    """Relation labels of ordered pairs of an image's own detections (online training pairs).

    Each detection is matched to its max-IoU same-class GT when that IoU is ``>= iou_threshold``
    (:func:`match_detections`). A pair (i, j) of detections is valid when both are matched and
    to two DIFFERENT GT objects; it then gets the label of that GT pair. All other pairs
    (unmatched detections, i == j, and two detections of the same GT object) are invalid: they are
    left out of the loss rather than labelled NONE, because the relation of an object with a
    duplicate of itself is undefined and a NONE label would teach the head that overlapping
    copies have no relation.

    Args: as :func:`match_detections`, plus gt_relations: (B, M, M) int32.
    Returns: labels (B, D, D) int32 (NONE on invalid pairs), pair_valid (B, D, D) bool.
    """
    matched_gt, matched = match_detections(det_boxes, det_classes, det_valid, gt_boxes,
                                           gt_classes, gt_valid, iou_threshold)
    gi = matched_gt[:, :, None]
    gj = matched_gt[:, None, :]
    pair_valid = matched[:, :, None] & matched[:, None, :] & (gi != gj)
    rel = jnp.asarray(gt_relations, jnp.int32)
    labels = jax.vmap(lambda r, a, b: r[a, b])(rel, jnp.broadcast_to(gi, pair_valid.shape),
                                               jnp.broadcast_to(gj, pair_valid.shape))
    labels = jnp.where(pair_valid, labels, NONE).astype(jnp.int32)
    return labels, pair_valid


# --------------------------------------------------------------------------------------------
# loss


def relation_loss(logits, labels, pair_valid):
    """Mean cross-entropy over the valid ordered pairs (0 when there are none).

    Args: logits: (B, D, D, 3) (``labels`` ids PARENT, CHILD, NONE); labels: (B, D, D) int32;
      pair_valid: (B, D, D) bool.
    """
    ce = softmax_cross_entropy(logits, labels)
    return safe_div(jnp.sum(jnp.where(pair_valid, ce, 0.0)), jnp.sum(pair_valid))


# --------------------------------------------------------------------------------------------
# reading a pair at test


def class_major_directions(probs, classes, scores):
    """The authors' reading of a pair: probs (B, D, D, 3) of every ordered pair (i, j) ->
    (B, D, D, 3) where the pair keeps only the direction (i, j) with i first in class-major
    order (class index ascending, then score descending, then slot), and (j, i) is its mirror
    (PARENT <-> CHILD). classes, scores (B, D)."""
    ci, cj = classes[:, :, None], classes[:, None, :]
    si, sj = scores[:, :, None], scores[:, None, :]
    d = classes.shape[1]
    slot = jnp.arange(d)
    first = (ci < cj) | ((ci == cj) & ((si > sj) | ((si == sj) & (slot[:, None] < slot[None]))))
    mirrored = jnp.swapaxes(probs, 1, 2)[..., list(MIRROR_INDEX)]
    return jnp.where(first[..., None], probs, mirrored)
