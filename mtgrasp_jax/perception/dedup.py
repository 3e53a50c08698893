"""Learned duplicate suppression (``model.dedup``; not in the paper; the synthetic default's):
the stage :class:`Dedup`.

After class-wise NMS two detections of DIFFERENT classes can sit on one object (a "bar" on
an L-shape's arm, an "ellipse" on a disc): NMS never compares them, and class-agnostic NMS
would also remove stacked objects, whose boxes overlap as much. This head looks at ordered
pairs (i, j) of the first K detections (by score, i before j) and says whether j is a
duplicate of i: j is not an object of its own but lies on the object that i found.

* :func:`pair_geometry` -> (B, K, K, 10 + 2 C) features of each ordered pair, from canvas
  boxes, scores and classes;
* :class:`DuplicateHead`: each detection's RoIAligned C4 features (B, K, g, g, C4) -> Dense
  (``obj_dim``) + ReLU; per pair [v_i, v_j, geometry] -> Dense + ReLU per ``dims`` -> a logit
  (B, K, K);
* :func:`rescore`: s_j <- s_j * (1 - max_i p(i, j)) over the valid pairs i < j, then the
  detections are re-sorted by the new scores.

Training labels (:func:`duplicate_targets`) come from the network's own test-time
detections during the online phase (``relation.online_after_steps``): (i, j) is a duplicate
pair when i is a true positive under the evaluation's matching, j is not, and j's
highest-IoU ground-truth box (any class, IoU > ``dedup.label_iou``) is the one i matched.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mtgrasp_jax.geometry import boxes as box_ops
from mtgrasp_jax.geometry.matching import greedy_one_to_one_match
from mtgrasp_jax.layers.pooling import RoIPooler
from mtgrasp_jax.ops.loss_terms import safe_div, sigmoid_cross_entropy
from mtgrasp_jax.perception.detection import Detections

NUM_GEOMETRY = 10  # pair_geometry's features besides the two class one-hots


def pair_geometry(boxes, scores, classes, num_classes: int, xp=jnp):
    """Features of every ordered pair (i, j) of K detections.

    boxes (B, K, 4) x1y1x2y2 canvas pixels; scores (B, K); classes (B, K) int (0..C-1,
    C = ``num_classes`` with background) -> (B, K, K, 10 + 2 C) float32: IoU(i, j),
    intersection / area(i), intersection / area(j), (cx_j - cx_i) / w_i, (cy_j - cy_i) / h_i,
    log(w_j / w_i), log(h_j / h_i), s_i, s_j, [c_i == c_j], one-hot(c_i), one-hot(c_j).
    Sides are floored at 1 px. ``xp=np`` computes it without JAX (e.g. for an exported head).
    """
    b = xp.asarray(boxes, xp.float32)
    w = xp.maximum(b[..., 2] - b[..., 0], 1.0)
    h = xp.maximum(b[..., 3] - b[..., 1], 1.0)
    cx = 0.5 * (b[..., 0] + b[..., 2])
    cy = 0.5 * (b[..., 1] + b[..., 3])
    area = w * h
    iw = xp.maximum(xp.minimum(b[:, :, None, 2], b[:, None, :, 2])
                    - xp.maximum(b[:, :, None, 0], b[:, None, :, 0]), 0.0)
    ih = xp.maximum(xp.minimum(b[:, :, None, 3], b[:, None, :, 3])
                    - xp.maximum(b[:, :, None, 1], b[:, None, :, 1]), 0.0)
    inter = iw * ih
    ai, aj = area[:, :, None], area[:, None, :]
    s = xp.asarray(scores, xp.float32)
    n, k = b.shape[:2]
    c = xp.asarray(classes).astype(xp.int32)
    onehot = xp.eye(num_classes, dtype=xp.float32)[c]  # (B, K, C)
    pair = (n, k, k)
    feats = [
        inter / (ai + aj - inter),
        inter / ai,
        inter / aj,
        (cx[:, None, :] - cx[:, :, None]) / w[:, :, None],
        (cy[:, None, :] - cy[:, :, None]) / h[:, :, None],
        xp.log(w[:, None, :] / w[:, :, None]),
        xp.log(h[:, None, :] / h[:, :, None]),
        xp.broadcast_to(s[:, :, None], pair),
        xp.broadcast_to(s[:, None, :], pair),
        (c[:, :, None] == c[:, None, :]).astype(xp.float32),
    ]
    geo = xp.stack(feats, axis=-1)
    oi = xp.broadcast_to(onehot[:, :, None, :], pair + (num_classes,))
    oj = xp.broadcast_to(onehot[:, None, :, :], pair + (num_classes,))
    return xp.concatenate([geo, oi, oj], axis=-1).astype(xp.float32)


class DuplicateHead(nn.Module):
    """(B, K, g, g, C4) pooled detections and (B, K, K, G) ``pair_geometry`` -> (B, K, K)
    logits of "j is a duplicate of i" (the module docstring)."""

    obj_dim: int = 256
    dims: Sequence[int] = (256,)

    @nn.compact
    def __call__(self, pooled, geometry):
        bsz, k = pooled.shape[:2]
        he = nn.initializers.he_normal()
        v = pooled.astype(jnp.float32).reshape(bsz, k, -1)
        v = nn.relu(nn.Dense(self.obj_dim, kernel_init=he, name="obj")(v))
        vi = jnp.broadcast_to(v[:, :, None, :], (bsz, k, k, self.obj_dim))
        vj = jnp.broadcast_to(v[:, None, :, :], (bsz, k, k, self.obj_dim))
        z = jnp.concatenate([vi, vj, geometry.astype(jnp.float32)], axis=-1)
        for i, d in enumerate(self.dims):
            z = nn.relu(nn.Dense(d, kernel_init=he, name=f"fc{i}")(z))
        return nn.Dense(1, name="out")(z)[..., 0]


def candidate_pairs(valid):
    """valid (B, K) bool -> (B, K, K) bool: the ordered pairs (i, j), i < j, both valid."""
    k = valid.shape[1]
    upper = jnp.triu(jnp.ones((k, k), bool), 1)
    return upper[None] & valid[:, :, None] & valid[:, None, :]


def rescore(scores, valid, dup_prob, pair_valid):
    """Lower each detection's score by its likeliest duplicate relation, then re-sort.

    scores (B, N), valid (B, N) bool: detections by score; dup_prob (B, K, K), pair_valid
    (B, K, K) for the first K <= N of them (:func:`candidate_pairs`). Returns new scores
    (B, N) (s_j * (1 - max_i p(i, j)) over the valid pairs, the others unchanged) and order
    (B, N) int32: the permutation that sorts them (valid first, by new score; stable).
    """
    k = dup_prob.shape[1]
    worst = jnp.max(jnp.where(pair_valid, dup_prob, 0.0), axis=1)  # (B, K): over i
    new = jnp.concatenate([scores[:, :k] * (1.0 - worst), scores[:, k:]], axis=1)
    key = jnp.where(valid, new, -1.0)
    order = jnp.argsort(-key, axis=1, stable=True).astype(jnp.int32)
    return new, order


# --------------------------------------------------------------------------------------------
# targets and loss


def duplicate_targets(det_boxes, det_classes, det_valid, gt_boxes, gt_classes, gt_valid,
                      match_iou=0.5, label_iou=0.3):
    """Labels of ordered detection pairs for the duplicate head (this module).

    With the evaluation's matching (``geometry.matching.greedy_one_to_one_match``, greedy
    one-to-one in score order, IoU ``> match_iou``): (i, j), i < j (i scored higher), is a
    duplicate pair when i matched a GT, j matched none, and j's highest-IoU valid GT of any
    class is i's GT with IoU ``> label_iou``.

    Returns: labels (B, D, D) bool; pair_valid (B, D, D) bool: i < j, both valid.
    """
    det_valid = jnp.asarray(det_valid, bool)
    iou = box_ops.pairwise_iou(jnp.asarray(det_boxes, jnp.float32),
                               jnp.asarray(gt_boxes, jnp.float32),
                               det_valid, jnp.asarray(gt_valid, bool), xp=jnp)
    matched = greedy_one_to_one_match(iou, det_classes, gt_classes, det_valid, gt_valid,
                                      match_iou, xp=jnp)
    best = jnp.argmax(iou, axis=-1).astype(jnp.int32)
    near = jnp.max(iou, axis=-1) > label_iou
    tp = matched >= 0
    labels = (tp[:, :, None] & ~tp[:, None, :] & near[:, None, :]
              & (best[:, None, :] == matched[:, :, None]))
    pair_valid = candidate_pairs(det_valid)
    return labels & pair_valid, pair_valid


def duplicate_loss(logits, labels, pair_valid):
    """Mean binary cross-entropy over the valid detection pairs (0 when there
    are none). logits (B, K, K); labels, pair_valid (B, K, K) bool."""
    ce = sigmoid_cross_entropy(logits, labels.astype(jnp.float32))
    return safe_div(jnp.sum(jnp.where(pair_valid, ce, 0.0)), jnp.sum(pair_valid))


# --------------------------------------------------------------------------------------------
# the stage


class DedupLoss(NamedTuple):
    """The duplicate head's loss term (:func:`duplicate_loss`), a scalar."""

    dedup: jax.Array


class Dedup(nn.Module):
    """The duplicate stage: :class:`DuplicateHead` (``dedup_head``, in the network's scope;
    absent when not ``enabled``) on the first K = ``max_detections`` detections, the rescoring
    and re-sorting, and its targets and loss. Built by :meth:`from_config`."""

    enabled: bool
    obj_dim: int
    dims: tuple[int, ...]
    num_classes: int
    pooler: RoIPooler           # the object pooling
    max_detections: int         # K
    score_threshold: float
    match_iou: float
    label_iou: float
    num_proposals: int          # the test-time proposals its training detections come from

    @classmethod
    def from_config(cls, model_cfg, num_classes: int) -> Dedup:
        dd = model_cfg.dedup
        return cls(enabled=bool(dd.enabled), obj_dim=dd.obj_dim, dims=tuple(dd.dims),
                   num_classes=num_classes, pooler=RoIPooler.for_objects(model_cfg),
                   max_detections=int(dd.max_detections),
                   score_threshold=float(dd.score_threshold), match_iou=dd.match_iou,
                   label_iou=dd.label_iou, num_proposals=int(model_cfg.rpn.post_nms_test))

    def setup(self):
        if self.enabled:
            self.dedup_head = DuplicateHead(obj_dim=self.obj_dim, dims=self.dims)

    def __call__(self, features, boxes, classes, scores, valid):
        """The head on the first K detections: boxes (B, N, 4) canvas pixels, classes, scores,
        valid (B, N), by score -> logits (B, K, K) of "j duplicates i" and pair_valid
        (B, K, K) (i < j, both valid with score > ``score_threshold``). The C4 features reach
        the head without gradient: its loss does not train the backbone."""
        k = min(self.max_detections, boxes.shape[1])
        b = boxes.shape[0]
        kb = jax.lax.stop_gradient(boxes[:, :k])
        ks = jax.lax.stop_gradient(scores[:, :k])
        kv = valid[:, :k] & (ks > self.score_threshold)
        pooled = self.pooler(jax.lax.stop_gradient(features), kb)
        geo = pair_geometry(kb, ks, classes[:, :k], self.num_classes)
        logits = self.dedup_head(pooled.reshape((b, k) + pooled.shape[1:]), geo)
        return logits, candidate_pairs(kv)

    def suppress(self, features, det: Detections) -> Detections:
        """The detections rescored (:func:`rescore`) and re-sorted; unchanged when not
        ``enabled``."""
        if not self.enabled:
            return det
        logits, pair_valid = self(features, det.boxes, det.classes, det.scores, det.valid)
        scores, order = rescore(det.scores, det.valid, jax.nn.sigmoid(logits), pair_valid)
        return det._replace(scores=scores).take(order)

    def train(self, features, props, prop_valid, batch, detect) -> DedupLoss:
        """The loss on this step's test-time detections: ``detect`` (the object branch's
        ``detect``) on the first ``num_proposals`` proposals, class-wise NMS, all without
        gradient; labels from :func:`duplicate_targets`."""
        n = min(self.num_proposals, props.shape[1])
        f = jax.lax.stop_gradient(features)
        det, _, _ = detect(f, props[:, :n], prop_valid[:, :n], batch["image_size"],
                           self.max_detections, self.score_threshold)
        boxes, scores = jax.lax.stop_gradient(det.boxes), jax.lax.stop_gradient(det.scores)
        logits, pair_valid = self(f, boxes, det.classes, scores, det.valid)
        k = logits.shape[1]
        labels, _ = duplicate_targets(
            boxes[:, :k], det.classes[:, :k],
            det.valid[:, :k] & (scores[:, :k] > self.score_threshold),
            batch["boxes"], batch["classes"], batch["object_valid"],
            match_iou=self.match_iou, label_iou=self.label_iou)
        return DedupLoss(duplicate_loss(logits, labels, pair_valid))
