"""Object detection (:class:`ObjectBranch`): the RoI pooling and feature branch, the object
head, RoI sampling and targets, its loss, the two-pass refinement and class-wise NMS.

The RoI feature vectors come from the branch of ``model.roi.head`` (``layers/roi_mlp.RoIBranch``:
the paper's conv5 copy + spatial mean, or the light MLP); the head maps them to class logits
(background = class 0) and class-specific box deltas. Boxes are x1y1x2y2 canvas pixels
(``docs/conventions.md``); static shapes.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mtgrasp_jax.geometry.boxes import CONTINUOUS, BoxConvention
from mtgrasp_jax.layers.pooling import RoIPooler
from mtgrasp_jax.layers.roi_mlp import RoIBranch
from mtgrasp_jax.ops import sampling
from mtgrasp_jax.ops.loss_terms import safe_div, smooth_l1, softmax_cross_entropy
from mtgrasp_jax.ops.nms import class_wise_nms
from mtgrasp_jax.ops.selection import gather_rows

_normal = nn.initializers.normal


class ObjectHead(nn.Module):
    """RoI feature vectors (R, F) -> class logits (R, C) and class-specific deltas (R, C, 4)."""

    num_classes: int

    @nn.compact
    def __call__(self, x):
        x = x.astype(jnp.float32)
        logits = nn.Dense(self.num_classes, kernel_init=_normal(0.01), name="cls")(x)
        deltas = nn.Dense(self.num_classes * 4, kernel_init=_normal(0.001), name="box")(x)
        return logits, deltas.reshape(x.shape[0], self.num_classes, 4)


# --------------------------------------------------------------------------------------------
# targets


class RoISampling(NamedTuple):
    """The training RoIs' sampling and matching rules and their box targets' stds
    (:func:`roi_targets`, which documents each); the defaults are Faster R-CNN's."""

    num_samples: int = 256
    fg_fraction: float = 0.25
    fg_iou: float = 0.5
    bg_iou_hi: float = 0.5
    bg_iou_lo: float = 0.0
    stds: tuple[float, ...] = (0.1, 0.1, 0.2, 0.2)

    @property
    def num_foreground(self) -> int:
        """The static number F of leading slots that hold every sampled foreground RoI."""
        return int(round(self.num_samples * self.fg_fraction))


def roi_targets(key, proposals, proposal_valid, gt_boxes, gt_classes, gt_valid,
                rule: RoISampling = RoISampling(), convention: BoxConvention = CONTINUOUS):
    """Sample RoIs for the detection head and assign their targets (Faster R-CNN).

    ``rule`` (:class:`RoISampling`) gives the fields named here. The valid GT boxes are appended
    to the proposals (as the reference), so every valid GT is a
    foreground candidate. A candidate is foreground when its max IoU with the valid GT boxes is
    ``>= fg_iou`` and background when it lies in ``[bg_iou_lo, bg_iou_hi)``. Per image at most
    ``int(num_samples * fg_fraction)`` foregrounds are sampled, then backgrounds fill up to
    ``num_samples`` as far as there are; unfilled slots are padding (``roi_valid`` False) rather
    than repeats (the PyTorch reference samples with replacement to fill all slots).

    Args:
      key: PRNG key. proposals: (B, P, 4) x1y1x2y2; proposal_valid: (B, P) bool.
      gt_boxes: (B, M, 4); gt_classes: (B, M) int32 (1..C); gt_valid: (B, M) bool.
    Returns dict, R = num_samples slots, foregrounds first (so the first
    ``int(num_samples * fg_fraction)`` slots hold every sampled foreground):
      rois: (B, R, 4); roi_valid: (B, R) bool; labels: (B, R) int32 class of the matched GT on
      foreground slots, 0 (background) elsewhere; box_targets: (B, R, 4) class-agnostic
      ``boxes.encode(matched GT, roi, stds)``, zero except on foreground slots; matched_gt: (B, R)
      int32 GT slot; is_fg: (B, R) bool; max_iou: (B, R); source: (B, R) int32 index into the
      concatenation ``[proposals, gt_boxes]`` (P + M candidates).
    ``convention`` (``geometry.boxes.BoxConvention``) measures the IoU and encodes the targets
    (``PY_FASTER_RCNN``: the "+1" IoU and ``boxes.encode_plus_one``).
    """
    proposals = jnp.asarray(proposals, jnp.float32)
    gt_boxes = jnp.asarray(gt_boxes, jnp.float32)
    gt_valid = jnp.asarray(gt_valid, bool)
    cand_boxes = jnp.concatenate([proposals, gt_boxes], axis=1)  # (B, P+M, 4)
    cand_valid = jnp.concatenate([jnp.asarray(proposal_valid, bool), gt_valid], axis=1)
    iou = convention.pairwise_iou(cand_boxes, gt_boxes, cand_valid, gt_valid, xp=jnp)
    max_iou = jnp.max(iou, axis=-1)
    matched = jnp.argmax(iou, axis=-1).astype(jnp.int32)
    any_gt = jnp.any(gt_valid, axis=-1, keepdims=True)
    fg = cand_valid & any_gt & (max_iou >= rule.fg_iou)
    bg = cand_valid & ~fg & (max_iou < rule.bg_iou_hi) & (max_iou >= rule.bg_iou_lo)

    keys = jax.random.split(key, proposals.shape[0])
    idx, is_pos, valid = jax.vmap(sampling.sample_indices, in_axes=(0, 0, 0, None, None))(
        keys, fg, bg, rule.num_samples, rule.fg_fraction)
    rois = gather_rows(cand_boxes, idx)
    matched_gt = gather_rows(matched, idx)
    is_fg = is_pos & valid
    cls = gather_rows(jnp.asarray(gt_classes, jnp.int32), matched_gt)
    labels = jnp.where(is_fg, cls, 0).astype(jnp.int32)
    box_targets = convention.encode(gather_rows(gt_boxes, matched_gt), rois, rule.stds, xp=jnp)
    box_targets = jnp.where(is_fg[..., None], box_targets, 0.0)
    return dict(rois=rois, roi_valid=valid, labels=labels, box_targets=box_targets,
                matched_gt=matched_gt, is_fg=is_fg, max_iou=gather_rows(max_iou, idx),
                source=idx)


# --------------------------------------------------------------------------------------------
# loss


def rcnn_loss(cls_logits, box_deltas, targets, beta=1.0):
    """Detection head loss.

    Args:
      cls_logits: (B, R, C) class logits, class 0 = background.
      box_deltas: (B, R, C, 4) class-specific deltas.
      targets: dict of :func:`roi_targets`: ``labels`` (B, R), ``box_targets`` (B, R, 4),
        ``roi_valid`` (B, R), ``is_fg`` (B, R).
    Returns:
      cls_loss: mean cross-entropy over the valid RoIs;
      box_loss: smooth-L1 of the GT class's deltas, summed over coordinates, on the foreground
        RoIs, divided by the number of valid RoIs.
    """
    labels = targets["labels"]
    valid = targets["roi_valid"]
    fg = targets["is_fg"] & valid
    n = jnp.sum(valid)
    ce = softmax_cross_entropy(cls_logits, labels)
    cls_loss = safe_div(jnp.sum(jnp.where(valid, ce, 0.0)), n)
    lab = jnp.clip(labels, 0, box_deltas.shape[2] - 1)
    box_deltas = jnp.take_along_axis(box_deltas, lab[:, :, None, None], axis=2)[:, :, 0]
    reg = jnp.sum(smooth_l1(box_deltas.astype(jnp.float32) - targets["box_targets"], beta), -1)
    box_loss = safe_div(jnp.sum(jnp.where(fg, reg, 0.0)), n)
    return cls_loss, box_loss


# --------------------------------------------------------------------------------------------
# decoding


def class_boxes(rois, box_deltas, image_size, stds, convention: BoxConvention = CONTINUOUS):
    """rois (B, R, 4), deltas (B, R, C, 4) -> class-specific boxes (B, R, C, 4), decoded with
    ``stds`` (``roi.box_stds``) and clipped to each image's valid (h, w) (B, 2) in
    ``convention``'s arithmetic (``PY_FASTER_RCNN``: ``boxes.decode_plus_one``,
    ``clip_to_image_plus_one``)."""
    hw = image_size.astype(jnp.float32)[:, None, None, :]
    boxes = convention.decode(box_deltas, rois[:, :, None, :], tuple(stds), xp=jnp)
    return convention.clip(boxes, hw[..., 0], hw[..., 1], xp=jnp)


def nms_detections(boxes, probs, roi_valid, nms_iou, max_output, score_threshold,
                   convention: BoxConvention = CONTINUOUS):
    """Class-wise NMS of class-specific boxes (B, R, C, 4) with class probabilities (B, R, C).

    Returns boxes (B, D, 4), classes (B, D) int32, scores (B, D), valid (B, D) bool, sorted by
    score, and keep_idx (B, D): the RoI each detection came from (``ops.nms.class_wise_nms``;
    ``convention``: the IoU's box arithmetic).
    """
    def one(b, s, v):
        idx, cls, score, keep = class_wise_nms(b, s, nms_iou, max_output, score_threshold,
                                               valid=v, convention=convention)
        return b[idx, cls], cls, score, keep, idx

    return jax.vmap(one)(boxes, probs, roi_valid)


# --------------------------------------------------------------------------------------------
# the stage


class Detections(NamedTuple):
    """Padded detections by score, canvas pixels: boxes (B, D, 4), classes (B, D) int32,
    scores (B, D), valid (B, D) bool, and keep_idx (B, D), the RoI each came from."""

    boxes: jax.Array
    classes: jax.Array
    scores: jax.Array
    valid: jax.Array
    keep_idx: jax.Array

    def take(self, order):
        """The detections in ``order`` (B, D) int32 per image."""
        bi = jnp.arange(order.shape[0])[:, None]
        return Detections(*(x[bi, order] for x in self))


class ObjectSample(NamedTuple):
    """The object branch's training pass: ``targets`` (dict of :func:`roi_targets`), pooled
    (B, R, g, g, C4), logits (B, R, C), deltas (B, R, C, 4) and ``loss``."""

    targets: dict
    pooled: jax.Array
    logits: jax.Array
    deltas: jax.Array
    loss: DetectionLoss


class DetectionLoss(NamedTuple):
    """The detection head's loss terms (:func:`rcnn_loss`): class and box, scalars."""

    cls: jax.Array
    box: jax.Array


class ObjectBranch(nn.Module):
    """The object stage: pooling (``pooler``), the feature branch (``obj_conv5`` or
    ``obj_mlp``, ``branch``), :class:`ObjectHead`, RoI sampling, refinement and class-wise NMS.
    Its submodules live in the network's scope (``nn.share_scope``). Built by
    :meth:`from_config`."""

    num_classes: int
    branch: RoIBranch
    pooler: RoIPooler
    box_stds: tuple[float, ...]
    convention: BoxConvention   # model.box_convention
    sampling: RoISampling
    refine_boxes: bool          # test.refine_boxes: a second pass on its own boxes
    nms_iou: float              # test.nms_iou
    max_detections: int         # test.max_detections
    score_threshold: float      # test.score_threshold
    box_beta: float

    @classmethod
    def from_config(cls, model_cfg, num_classes: int, box_beta: float) -> ObjectBranch:
        c, r = model_cfg, model_cfg.roi
        return cls(
            num_classes=num_classes,
            branch=RoIBranch.from_config(r.head, r.mlp_dims, c.backbone, jnp.dtype(c.dtype)),
            pooler=RoIPooler.for_objects(c), box_stds=tuple(r.box_stds),
            convention=BoxConvention.named(c.box_convention),
            sampling=RoISampling(r.batch_per_image, r.fg_fraction, r.fg_iou, r.bg_iou_hi,
                                 r.bg_iou_lo, tuple(r.box_stds)),
            refine_boxes=bool(c.test.refine_boxes), nms_iou=c.test.nms_iou,
            max_detections=int(c.test.max_detections),
            score_threshold=float(c.test.score_threshold), box_beta=box_beta)

    def setup(self):
        self.features = self.branch.build("obj")
        self.object_head = ObjectHead(self.num_classes)

    def heads(self, pooled):
        """Pooled RoIs (R, g, g, C4) -> logits (R, C), deltas (R, C, 4)."""
        return self.object_head(self.features(pooled))

    def layers(self):
        """The modules in their order, for the ONNX graph: (feature branch, head)."""
        return self.features, self.object_head

    def __call__(self, features, rois):
        """rois (B, R, 4) -> pooled (B, R, g, g, C4), logits (B, R, C), deltas (B, R, C, 4)."""
        b, n = rois.shape[:2]
        pooled = self.pooler(features, rois)
        logits, deltas = self.heads(pooled)
        return (pooled.reshape((b, n) + pooled.shape[1:]), logits.reshape(b, n, -1),
                deltas.reshape(b, n, self.num_classes, 4))

    def detections(self, rois, roi_valid, cls_logits, box_deltas, image_size, max_output,
                   score_threshold):
        """Class-wise NMS of the RoIs' class-specific boxes -> the tuple of
        :class:`Detections`' fields."""
        probs = jax.nn.softmax(cls_logits, axis=-1)
        boxes = class_boxes(rois, box_deltas, image_size, self.box_stds, self.convention)
        return nms_detections(boxes, probs, roi_valid, self.nms_iou, max_output,
                              score_threshold, convention=self.convention)

    def detect(self, features, props, prop_valid, image_size, max_output=None,
               score_threshold=None):
        """The object head on the proposals (B, R, 4), then class-wise NMS (by default
        ``test.max_detections`` above ``test.score_threshold``).

        With ``test.refine_boxes`` (not in the paper; iterative box regression as in Cascade
        R-CNN's ablations) a second pass: each RoI moves to its box of its best foreground
        class (decoded, clipped), is pooled and classified again, the two passes' class
        probabilities are averaged, and the boxes are the second pass's.
        Returns :class:`Detections`, and the rois (B, R, 4) and pooled features
        (B, R, g, g, C4) they came from.
        """
        def one_pass(rois):
            pooled, logits, deltas = self(features, rois)
            boxes = class_boxes(rois, deltas, image_size, self.box_stds, self.convention)
            return jax.nn.softmax(logits, axis=-1), boxes, pooled

        probs, boxes, pooled = one_pass(props)
        if self.refine_boxes:
            best = jnp.argmax(probs[..., 1:], axis=-1) + 1
            props = jnp.take_along_axis(boxes, best[..., None, None], axis=2)[:, :, 0]
            probs2, boxes, pooled = one_pass(props)
            probs = 0.5 * (probs + probs2)
        det = nms_detections(
            boxes, probs, prop_valid, self.nms_iou,
            self.max_detections if max_output is None else max_output,
            self.score_threshold if score_threshold is None else score_threshold,
            convention=self.convention)
        return Detections(*det), props, pooled

    def sample_detections(self, sample: ObjectSample, image_size, max_output: int,
                          score_threshold: float) -> Detections:
        """Class-wise NMS of the training sample's RoIs (the online relation pairs'
        detections), boxes without gradient."""
        t = sample.targets
        det = Detections(*self.detections(t["rois"], t["roi_valid"], sample.logits,
                                          sample.deltas, image_size, max_output,
                                          score_threshold))
        return det._replace(boxes=jax.lax.stop_gradient(det.boxes))

    def proposal_detections(self, features, props, prop_valid, image_size, num_proposals: int,
                            max_output: int, score_threshold: float) -> Detections:
        """:meth:`detect` on the first ``num_proposals`` proposals (B, P, 4) (by objectness;
        all of them when P is smaller), as the authors' online relation pairs take them:
        up to ``max_output`` detections above ``score_threshold``, boxes without gradient."""
        n = min(int(num_proposals), props.shape[1])
        det, _, _ = self.detect(features, props[:, :n], prop_valid[:, :n], image_size,
                                max_output, score_threshold)
        return det._replace(boxes=jax.lax.stop_gradient(det.boxes))

    def train(self, key, features, props, prop_valid, batch) -> ObjectSample:
        """Sample RoIs against the ground truth, run the head on them, and its loss."""
        targets = roi_targets(
            key, props, prop_valid, batch["boxes"], batch["classes"], batch["object_valid"],
            self.sampling, self.convention)
        pooled, logits, deltas = self(features, targets["rois"])
        loss = DetectionLoss(*rcnn_loss(logits, deltas, targets, beta=self.box_beta))
        return ObjectSample(targets, pooled, logits, deltas, loss)
