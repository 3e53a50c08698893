"""Object detection: the object head, RoI sampling and targets, its loss, and class-wise NMS.

The RoI feature vectors come from ``model.roi_features`` (the paper's conv5 copy + spatial
mean, or the light MLP); this module maps them to class logits (background = class 0) and
class-specific box deltas, samples the training RoIs against the ground truth, and decodes
detections. Boxes are x1y1x2y2 canvas pixels (``docs/conventions.md``); static shapes.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from mtgrasp_jax.geometry import boxes as box_ops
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


def roi_targets(key, proposals, proposal_valid, gt_boxes, gt_classes, gt_valid, num_samples=256,
                fg_fraction=0.25, fg_iou=0.5, bg_iou_hi=0.5, bg_iou_lo=0.0,
                stds=(0.1, 0.1, 0.2, 0.2), plus_one: bool = False):
    """Sample RoIs for the detection head and assign their targets (Faster R-CNN).

    The valid GT boxes are appended to the proposals (as the reference), so every valid GT is a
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
    ``plus_one``: py-faster-rcnn's "+1" IoU for the sampling and ``boxes.encode_plus_one``
    targets.
    """
    proposals = jnp.asarray(proposals, jnp.float32)
    gt_boxes = jnp.asarray(gt_boxes, jnp.float32)
    gt_valid = jnp.asarray(gt_valid, bool)
    cand_boxes = jnp.concatenate([proposals, gt_boxes], axis=1)  # (B, P+M, 4)
    cand_valid = jnp.concatenate([jnp.asarray(proposal_valid, bool), gt_valid], axis=1)
    iou = box_ops.pairwise_iou(cand_boxes, gt_boxes, cand_valid, gt_valid, xp=jnp,
                               plus_one=plus_one)
    max_iou = jnp.max(iou, axis=-1)
    matched = jnp.argmax(iou, axis=-1).astype(jnp.int32)
    any_gt = jnp.any(gt_valid, axis=-1, keepdims=True)
    fg = cand_valid & any_gt & (max_iou >= fg_iou)
    bg = cand_valid & ~fg & (max_iou < bg_iou_hi) & (max_iou >= bg_iou_lo)

    keys = jax.random.split(key, proposals.shape[0])
    idx, is_pos, valid = jax.vmap(sampling.sample_indices, in_axes=(0, 0, 0, None, None))(
        keys, fg, bg, num_samples, fg_fraction)
    rois = gather_rows(cand_boxes, idx)
    matched_gt = gather_rows(matched, idx)
    is_fg = is_pos & valid
    cls = gather_rows(jnp.asarray(gt_classes, jnp.int32), matched_gt)
    labels = jnp.where(is_fg, cls, 0).astype(jnp.int32)
    encode = box_ops.encode_plus_one if plus_one else box_ops.encode
    box_targets = encode(gather_rows(gt_boxes, matched_gt), rois, stds, xp=jnp)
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


def class_boxes(rois, box_deltas, image_size, stds, plus_one: bool = False):
    """rois (B, R, 4), deltas (B, R, C, 4) -> class-specific boxes (B, R, C, 4), decoded with
    ``stds`` (``roi.box_stds``) and clipped to each image's valid (h, w) (B, 2); ``plus_one``:
    py-faster-rcnn's decode and clip (``boxes.decode_plus_one``, ``clip_to_image_plus_one``)."""
    hw = image_size.astype(jnp.float32)[:, None, None, :]
    if plus_one:
        boxes = box_ops.decode_plus_one(box_deltas, rois[:, :, None, :], tuple(stds), xp=jnp)
        return box_ops.clip_to_image_plus_one(boxes, hw[..., 0], hw[..., 1], xp=jnp)
    boxes = box_ops.decode(box_deltas, rois[:, :, None, :], tuple(stds), xp=jnp)
    return box_ops.clip_to_image(boxes, hw[..., 0], hw[..., 1], xp=jnp)


def nms_detections(boxes, probs, roi_valid, nms_iou, max_output, score_threshold,
                   plus_one: bool = False):
    """Class-wise NMS of class-specific boxes (B, R, C, 4) with class probabilities (B, R, C).

    Returns boxes (B, D, 4), classes (B, D) int32, scores (B, D), valid (B, D) bool, sorted by
    score, and keep_idx (B, D): the RoI each detection came from (``ops.nms.class_wise_nms``;
    ``plus_one``: its "+1" IoU).
    """
    def one(b, s, v):
        idx, cls, score, keep = class_wise_nms(b, s, nms_iou, max_output, score_threshold,
                                               valid=v, plus_one=plus_one)
        return b[idx, cls], cls, score, keep, idx

    return jax.vmap(one)(boxes, probs, roi_valid)
