"""The region proposal stage (:class:`RPN`): its head, anchors, anchor labels, loss and
proposals.

Anchors are ``ops.anchors.rpn_anchors`` of the C4 map (stride 16), ordered (y, x, a); boxes
are x1y1x2y2 canvas pixels (``docs/conventions.md``); the ground truth comes in the padded
batch layout of ``data/record.py`` (``M`` object slots with ``gt_valid``). All functions are
static-shape, jit-compatible and batched over B images.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.geometry.boxes import CONTINUOUS, BoxConvention
from mtgrasp_jax.layers.resnet import FEATURE_STRIDE
from mtgrasp_jax.ops import sampling
from mtgrasp_jax.ops.anchors import rpn_anchors, rpn_anchors_py_faster_rcnn
from mtgrasp_jax.ops.loss_terms import safe_div, sigmoid_cross_entropy, smooth_l1
from mtgrasp_jax.ops.nms import nms
from mtgrasp_jax.ops.selection import gather_rows, kth_largest

RPN_FG = 1
RPN_BG = 0
RPN_IGNORE = -1

_normal = nn.initializers.normal


class AnchorLabelling(NamedTuple):
    """The RPN's anchor labelling and sampling rules (:func:`rpn_label_candidates`,
    :func:`rpn_targets`, which documents each); the defaults are py-faster-rcnn's."""

    positive_iou: float = 0.7
    negative_iou: float = 0.3
    num_samples: int = 256
    positive_fraction: float = 0.5
    allowed_border: float = 0.0
    positive_top_k: int = 0
    top_k_min_iou: float | None = None


class ProposalCounts(NamedTuple):
    """Boxes kept before and after the proposals' NMS (:func:`propose`)."""

    pre_nms: int
    post_nms: int


class RPNLoss(NamedTuple):
    """The RPN's loss terms (:func:`rpn_loss`): objectness and box, scalars."""

    cls: jax.Array
    box: jax.Array


class RPN(nn.Module):
    """The region proposal stage: its head, anchors, proposals, targets and loss.

    The head: a 3x3 conv + ReLU, then 1x1 objectness and 1x1 box deltas; features
    (B, h, w, C4) -> logits (B, h*w*A) (objectness, sigmoid), deltas (B, h*w*A, 4), ordered
    (y, x, a) like the anchors (``ops.anchors.rpn_anchors`` of the (h, w) C4 map, or
    ``rpn_anchors_py_faster_rcnn`` under ``PY_FASTER_RCNN``). Built by :meth:`from_config`.
    """

    num_anchors: int
    hidden: int
    dtype: jnp.dtype
    feature_size: tuple[int, int]          # (h, w) of the canvas's C4 map
    base_size: float
    scales: tuple[float, ...]
    ratios: tuple[float, ...]
    convention: BoxConvention              # model.box_convention
    nms_iou: float
    min_size: float
    train_counts: ProposalCounts
    test_counts: ProposalCounts
    labelling: AnchorLabelling
    box_beta: float                        # the box loss's smooth-L1 beta

    @classmethod
    def from_config(cls, model_cfg, feature_size, box_beta: float) -> RPN:
        r = model_cfg.rpn
        return cls(
            num_anchors=len(r.scales) * len(r.ratios), hidden=int(r.hidden),
            dtype=jnp.dtype(model_cfg.dtype), feature_size=tuple(feature_size),
            base_size=r.base_size, scales=tuple(r.scales), ratios=tuple(r.ratios),
            convention=BoxConvention.named(model_cfg.box_convention), nms_iou=r.nms_iou,
            min_size=r.min_size, train_counts=ProposalCounts(r.pre_nms_train, r.post_nms_train),
            test_counts=ProposalCounts(r.pre_nms_test, r.post_nms_test),
            labelling=AnchorLabelling(
                r.positive_iou, r.negative_iou, r.batch_per_image, r.fg_fraction,
                float(r.allowed_border), int(r.positive_top_k), r.top_k_min_iou),
            box_beta=box_beta)

    @nn.compact
    def __call__(self, features):
        """features (B, h, w, C4) -> logits (B, h*w*A), deltas (B, h*w*A, 4), float32."""
        x = nn.relu(nn.Conv(self.hidden, (3, 3), padding=1, dtype=self.dtype,
                            kernel_init=_normal(0.01), name="conv")(features))
        logits = nn.Conv(self.num_anchors, (1, 1), dtype=self.dtype,
                         kernel_init=_normal(0.01), name="cls")(x)
        deltas = nn.Conv(self.num_anchors * 4, (1, 1), dtype=self.dtype,
                         kernel_init=_normal(0.01), name="box")(x)
        b = features.shape[0]
        return (logits.reshape(b, -1).astype(jnp.float32),
                deltas.reshape(b, -1, 4).astype(jnp.float32))

    def anchors(self) -> np.ndarray:
        """(h*w*A, 4) anchors of the canvas (a NumPy constant)."""
        make = rpn_anchors_py_faster_rcnn if self.convention.inclusive else rpn_anchors
        h, w = self.feature_size
        return make(h, w, stride=FEATURE_STRIDE, base_size=self.base_size, scales=self.scales,
                    ratios=self.ratios)

    def propose(self, logits, deltas, image_size, pre_nms: int, post_nms: int):
        """:func:`propose` on the head's outputs -> (B, post_nms, 4), valid (B, post_nms)."""
        return propose(logits, deltas, self.anchors(), image_size,
                       ProposalCounts(pre_nms, post_nms), self.nms_iou, self.min_size,
                       convention=self.convention)

    def proposals(self, features, image_size):
        """The test-time proposals (``rpn.pre_nms_test`` -> ``post_nms_test``) of features
        (B, h, w, C4) -> boxes (B, P, 4), valid (B, P)."""
        return self.propose(*self(features), image_size, *self.test_counts)

    def train(self, key, features, batch):
        """The training pass: the head, the sampled anchor targets and the loss, and the
        training proposals -> (proposals (B, P, 4), valid (B, P), :class:`RPNLoss`)."""
        logits, deltas = self(features)
        targets = rpn_targets(
            key, jnp.asarray(self.anchors()), batch["boxes"], batch["object_valid"],
            batch["image_size"], self.labelling, convention=self.convention)
        props, valid = self.propose(logits, deltas, batch["image_size"], *self.train_counts)
        loss = RPNLoss(*rpn_loss(logits, deltas, targets, beta=self.box_beta))
        return props, valid, loss


# --------------------------------------------------------------------------------------------
# targets


def rpn_label_candidates(anchors, gt_boxes, gt_valid, image_size,
                         rule: AnchorLabelling = AnchorLabelling(),
                         convention: BoxConvention = CONTINUOUS):
    """RPN anchor labelling before sampling (Faster R-CNN rules), batched.

    Args:
      anchors: (A, 4) x1y1x2y2 canvas pixels (``ops.anchors.rpn_anchors``).
      gt_boxes: (B, M, 4); gt_valid: (B, M) bool.
      image_size: (B, 2) ``(h, w)`` of the valid image inside the canvas.
      rule: :class:`AnchorLabelling`, of which this reads
      positive_iou, negative_iou: thresholds; allowed_border: pixels an anchor may stick out
        of the valid image and still be labelled (py-faster-rcnn: 0); negative: every anchor
        is labelled (Detectron2's ``BOUNDARY_THRESH = -1``), which also trains the anchor
        shapes that cross the boundary wherever they are placed.
      positive_top_k: k > 0 also makes positive, for every valid GT, its k inside anchors of
        highest IoU (all anchors tied with the k-th count) that reach ``negative_iou``; an
        ATSS-style rule (not in the paper) so that an object whose best anchors stay below
        ``positive_iou`` (a thin bar between two rows of anchor centres) gets k positives
        instead of one. 0: the paper's rule only. top_k_min_iou: the IoU those anchors must
        reach instead (None: ``negative_iou``).
      convention: ``PY_FASTER_RCNN``: py-faster-rcnn's rules (``anchor_target_layer``): the
        "+1" IoU (``boxes.pairwise_iou_plus_one``) and ``x2 < w + border``, ``y2 < h + border``
        (strict) for inside (``BoxConvention.ends_inside``).
    Returns dict:
      inside: (B, A) bool, the anchor lies within ``[-border, w + border] x [-border, h + border]``
        (all True for a negative border); anchors that cross the boundary are ignored
        (neither positive nor negative);
      positive: (B, A) bool, inside and (max IoU >= positive_iou, or the anchor attains the
        maximum IoU of some valid GT over the inside anchors; all tied anchors count, as
        py-faster-rcnn; a GT that overlaps no inside anchor (max IoU 0) creates none; or,
        with ``positive_top_k``, it is one of a GT's top k);
      negative: (B, A) bool, inside, not positive and max IoU < negative_iou;
      max_iou: (B, A); matched_gt: (B, A) int32 slot of the max-IoU GT (0 when there is none).
    """
    anchors = jnp.asarray(anchors, jnp.float32)
    gt_boxes = jnp.asarray(gt_boxes, jnp.float32)
    gt_valid = jnp.asarray(gt_valid, bool)
    size = jnp.asarray(image_size, jnp.float32)
    h = size[:, 0:1]
    w = size[:, 1:2]
    b = float(rule.allowed_border)
    if b < 0:
        inside = jnp.ones((size.shape[0], anchors.shape[0]), bool)
    else:
        ends_inside = convention.ends_inside
        inside = ((anchors[None, :, 0] >= -b) & (anchors[None, :, 1] >= -b)
                  & ends_inside(anchors[None, :, 2], w + b, xp=jnp)
                  & ends_inside(anchors[None, :, 3], h + b, xp=jnp))

    iou = convention.pairwise_iou(anchors[None], gt_boxes, valid_b=gt_valid,
                                  xp=jnp)  # (B, A, M)
    max_iou = jnp.max(iou, axis=-1)
    matched = jnp.argmax(iou, axis=-1).astype(jnp.int32)

    iou_in = jnp.where(inside[:, :, None], iou, -1.0)
    gt_max = jnp.max(iou_in, axis=1)  # (B, M) best IoU of each GT over inside anchors
    gt_ok = gt_valid & (gt_max > 0)
    best = jnp.any((iou_in == gt_max[:, None, :]) & gt_ok[:, None, :], axis=-1)

    positive = inside & ((max_iou >= rule.positive_iou) | best)
    if rule.positive_top_k:
        k = min(int(rule.positive_top_k), anchors.shape[0])
        kth = kth_largest(jnp.swapaxes(iou_in, 1, 2), k)  # (B, M)
        floor = rule.negative_iou if rule.top_k_min_iou is None else rule.top_k_min_iou
        top = (iou_in >= kth[:, None, :]) & (iou_in >= floor) & gt_valid[:, None, :]
        positive = positive | (inside & jnp.any(top, axis=-1))
    negative = inside & ~positive & (max_iou < rule.negative_iou)
    return dict(inside=inside, positive=positive, negative=negative, max_iou=max_iou,
                matched_gt=matched)


def rpn_targets(key, anchors, gt_boxes, gt_valid, image_size,
                rule: AnchorLabelling = AnchorLabelling(), stds=(1.0, 1.0, 1.0, 1.0),
                convention: BoxConvention = CONTINUOUS):
    """Sampled RPN classification labels and box regression targets.

    Args:
      key: PRNG key (split per image).
      anchors: (A, 4); gt_boxes: (B, M, 4); gt_valid: (B, M); image_size: (B, 2) ``(h, w)``.
      rule: :class:`AnchorLabelling`; see :func:`rpn_label_candidates` for the labelling
        rules; then per image at most ``int(num_samples * positive_fraction)`` positives are
        sampled and negatives fill up to ``num_samples`` (as many as available).
      stds: the deltas' stds; convention: ``geometry.boxes.BoxConvention``.
    Returns dict (candidates of :func:`rpn_label_candidates` plus):
      labels: (B, A) int32, 1 foreground, 0 background, -1 ignored (not sampled);
      deltas: (B, A, 4) float32 ``convention.encode(matched GT, anchor, stds)``
        (``PY_FASTER_RCNN``: ``boxes.encode_plus_one``); zero where ``labels != 1``.
    """
    anchors = jnp.asarray(anchors, jnp.float32)
    gt_boxes = jnp.asarray(gt_boxes, jnp.float32)
    cand = rpn_label_candidates(anchors, gt_boxes, gt_valid, image_size, rule, convention)
    bsz = gt_boxes.shape[0]
    keys = jax.random.split(key, bsz)
    pos_sel, neg_sel = jax.vmap(sampling.sample_mask, in_axes=(0, 0, 0, None, None))(
        keys, cand["positive"], cand["negative"], rule.num_samples, rule.positive_fraction)
    labels = jnp.where(pos_sel, RPN_FG, jnp.where(neg_sel, RPN_BG, RPN_IGNORE)).astype(jnp.int32)
    matched_boxes = gather_rows(gt_boxes, cand["matched_gt"])  # (B, A, 4)
    deltas = convention.encode(matched_boxes, anchors[None], stds, xp=jnp)
    deltas = jnp.where(pos_sel[..., None], deltas, 0.0)
    return dict(cand, labels=labels, deltas=deltas)


# --------------------------------------------------------------------------------------------
# loss


def rpn_loss(cls_logits, box_deltas, targets, beta=1.0 / 9.0):
    """RPN objectness and box loss.

    Args:
      cls_logits: (B, A) objectness logits (sigmoid cross-entropy).
      box_deltas: (B, A, 4) predicted deltas (same stds as the targets).
      targets: dict of :func:`rpn_targets`: ``labels`` (B, A) in {1, 0, -1}, ``deltas``
        (B, A, 4).
      beta: smooth-L1 beta (1/9 = py-faster-rcnn's sigma 3; ``ops.loss_terms``).
    Returns:
      cls_loss: mean cross-entropy over the sampled anchors (label >= 0) of the whole batch;
      box_loss: smooth-L1 summed over the 4 coordinates of the positive anchors, divided by the
        number of sampled anchors (py-faster-rcnn's outside weights 1 / num_examples).
    """
    labels = targets["labels"]
    sampled = labels >= 0
    fg = labels == 1
    n = jnp.sum(sampled)
    ce = sigmoid_cross_entropy(cls_logits, fg)
    cls_loss = safe_div(jnp.sum(jnp.where(sampled, ce, 0.0)), n)
    reg = jnp.sum(smooth_l1(box_deltas.astype(jnp.float32) - targets["deltas"], beta), axis=-1)
    box_loss = safe_div(jnp.sum(jnp.where(fg, reg, 0.0)), n)
    return cls_loss, box_loss


# --------------------------------------------------------------------------------------------
# proposals


def propose(rpn_logits, rpn_deltas, anchors, image_size, counts: ProposalCounts,
            nms_iou: float, min_size: float, convention: BoxConvention = CONTINUOUS):
    """Proposals per image, no gradient.

    rpn_logits (B, A), rpn_deltas (B, A, 4) of the :class:`RPN` head; anchors (A, 4); image_size
    (B, 2) valid ``(h, w)``. The deltas decode onto the anchors, the boxes are clipped to the
    image, those with a side under ``min_size`` are invalid, and NMS at ``nms_iou`` keeps up to
    ``counts.post_nms`` of the ``counts.pre_nms`` best by objectness. -> boxes (B, post_nms, 4)
    canvas pixels, by score, and valid (B, post_nms) bool. ``convention``: the box arithmetic of
    decoding, clipping and the NMS IoU (``PY_FASTER_RCNN``: ``boxes.decode_plus_one``,
    ``clip_to_image_plus_one``, "+1" IoU).
    """
    anchors = jnp.asarray(anchors)
    hw = image_size.astype(jnp.float32)
    boxes = convention.decode(jax.lax.stop_gradient(rpn_deltas), anchors, xp=jnp)
    boxes = convention.clip(boxes, hw[:, 0:1], hw[:, 1:2], xp=jnp)
    wh = boxes[..., 2:] - boxes[..., :2]
    valid = jnp.all(wh >= min_size, axis=-1)
    scores = jax.lax.stop_gradient(rpn_logits)
    pre = min(counts.pre_nms, anchors.shape[0])
    post = min(counts.post_nms, pre)

    def one(b, s, v):
        idx, keep = nms(b, s, nms_iou, post, valid=v, pre_nms_top_k=pre,
                        convention=convention)
        return b[idx], keep

    props, keep = jax.vmap(one)(boxes, scores, valid)
    return props, keep
