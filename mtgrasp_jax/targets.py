"""Training targets: RPN anchors, RoI sampling, grasp anchors, relation pairs, object masks.

All functions are static-shape and jit-compatible (no boolean-mask indexing, no Python loops over
boxes) and batched over B images. Boxes are x1y1x2y2 canvas pixels (``geometry/boxes.py``),
grasps ``(cx, cy, w, h, theta)`` (``geometry/grasps.py``), relation ids from ``labels.py``;
the ground truth arrives in the padded batch layout of ``data/record.py`` (``M`` object slots
with ``gt_valid``, ``G`` grasp slots with ``grasp_valid`` and ``grasp_owner`` = object slot).
Static settings (thresholds, counts, stds) are plain Python arguments: bind them with
``functools.partial`` before ``jax.jit``.

Randomness: one PRNG key per call, split into one key per image (``jax.random.split(key, B)``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mtgrasp_jax import labels as rel_labels
from mtgrasp_jax.geometry import boxes as box_ops
from mtgrasp_jax.geometry import grasps as grasp_ops
from mtgrasp_jax.model.dedup import candidate_pairs
from mtgrasp_jax.ops import anchors as anchor_ops
from mtgrasp_jax.ops import sampling
from mtgrasp_jax.ops.roi_align import roi_align_gather
from mtgrasp_jax.ops.selection import kth_largest

RPN_FG = 1
RPN_BG = 0
RPN_IGNORE = -1


def _gather_rows(x, idx):
    """x: (B, N, ...) and idx: (B, ...) int -> x[b, idx[b, ...]]."""
    return jax.vmap(lambda a, i: a[i])(x, idx)


# --------------------------------------------------------------------------------------------
# RPN


def rpn_label_candidates(anchors, gt_boxes, gt_valid, image_size, positive_iou=0.7,
                         negative_iou=0.3, allowed_border=0.0, positive_top_k=0,
                         top_k_min_iou=None):
    """RPN anchor labelling before sampling (Faster R-CNN rules), batched.

    Args:
      anchors: (A, 4) x1y1x2y2 canvas pixels (``ops.anchors.rpn_anchors``).
      gt_boxes: (B, M, 4); gt_valid: (B, M) bool.
      image_size: (B, 2) ``(h, w)`` of the valid image inside the canvas.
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
    b = float(allowed_border)
    if b < 0:
        inside = jnp.ones((size.shape[0], anchors.shape[0]), bool)
    else:
        inside = ((anchors[None, :, 0] >= -b) & (anchors[None, :, 1] >= -b)
                  & (anchors[None, :, 2] <= w + b) & (anchors[None, :, 3] <= h + b))  # (B, A)

    iou = box_ops.pairwise_iou(anchors[None], gt_boxes, valid_b=gt_valid, xp=jnp)  # (B, A, M)
    max_iou = jnp.max(iou, axis=-1)
    matched = jnp.argmax(iou, axis=-1).astype(jnp.int32)

    iou_in = jnp.where(inside[:, :, None], iou, -1.0)
    gt_max = jnp.max(iou_in, axis=1)  # (B, M) best IoU of each GT over inside anchors
    gt_ok = gt_valid & (gt_max > 0)
    best = jnp.any((iou_in == gt_max[:, None, :]) & gt_ok[:, None, :], axis=-1)

    positive = inside & ((max_iou >= positive_iou) | best)
    if positive_top_k:
        k = min(int(positive_top_k), anchors.shape[0])
        kth = kth_largest(jnp.swapaxes(iou_in, 1, 2), k)  # (B, M)
        floor = negative_iou if top_k_min_iou is None else top_k_min_iou
        top = (iou_in >= kth[:, None, :]) & (iou_in >= floor) & gt_valid[:, None, :]
        positive = positive | (inside & jnp.any(top, axis=-1))
    negative = inside & ~positive & (max_iou < negative_iou)
    return dict(inside=inside, positive=positive, negative=negative, max_iou=max_iou,
                matched_gt=matched)


def rpn_targets(key, anchors, gt_boxes, gt_valid, image_size, positive_iou=0.7,
                negative_iou=0.3, num_samples=256, positive_fraction=0.5,
                stds=(1.0, 1.0, 1.0, 1.0), allowed_border=0.0, positive_top_k=0,
                top_k_min_iou=None):
    """Sampled RPN classification labels and box regression targets.

    Args:
      key: PRNG key (split per image).
      anchors: (A, 4); gt_boxes: (B, M, 4); gt_valid: (B, M); image_size: (B, 2) ``(h, w)``.
      See :func:`rpn_label_candidates` for the labelling rules; then per image at most
      ``int(num_samples * positive_fraction)`` positives are sampled and negatives fill up to
      ``num_samples`` (as many as available).
    Returns dict (candidates of :func:`rpn_label_candidates` plus):
      labels: (B, A) int32, 1 foreground, 0 background, -1 ignored (not sampled);
      deltas: (B, A, 4) float32 ``boxes.encode(matched GT, anchor, stds)``; zero where
        ``labels != 1``.
    """
    anchors = jnp.asarray(anchors, jnp.float32)
    gt_boxes = jnp.asarray(gt_boxes, jnp.float32)
    cand = rpn_label_candidates(anchors, gt_boxes, gt_valid, image_size, positive_iou,
                                negative_iou, allowed_border, positive_top_k, top_k_min_iou)
    bsz = gt_boxes.shape[0]
    keys = jax.random.split(key, bsz)
    pos_sel, neg_sel = jax.vmap(sampling.sample_mask, in_axes=(0, 0, 0, None, None))(
        keys, cand["positive"], cand["negative"], num_samples, positive_fraction)
    labels = jnp.where(pos_sel, RPN_FG, jnp.where(neg_sel, RPN_BG, RPN_IGNORE)).astype(jnp.int32)
    matched_boxes = _gather_rows(gt_boxes, cand["matched_gt"])  # (B, A, 4)
    deltas = box_ops.encode(matched_boxes, anchors[None], stds, xp=jnp)
    deltas = jnp.where(pos_sel[..., None], deltas, 0.0)
    return dict(cand, labels=labels, deltas=deltas)


# --------------------------------------------------------------------------------------------
# RoIs


def roi_targets(key, proposals, proposal_valid, gt_boxes, gt_classes, gt_valid, num_samples=256,
                fg_fraction=0.25, fg_iou=0.5, bg_iou_hi=0.5, bg_iou_lo=0.0,
                stds=(0.1, 0.1, 0.2, 0.2), num_classes: int | None = None,
                balance_fg: bool = False):
    """Sample RoIs for the detection head and assign their targets (Faster R-CNN).

    The valid GT boxes are appended to the proposals (as the reference), so every valid GT is a
    foreground candidate. A candidate is foreground when its max IoU with the valid GT boxes is
    ``>= fg_iou`` and background when it lies in ``[bg_iou_lo, bg_iou_hi)``. Per image at most
    ``int(num_samples * fg_fraction)`` foregrounds are sampled, then backgrounds fill up to
    ``num_samples`` as far as there are; unfilled slots are padding (``roi_valid`` False) rather
    than repeats (the PyTorch reference samples with replacement to fill all slots).
    ``balance_fg`` (``roi.balance_fg``, not in the reference): the foregrounds are sampled
    GT object by GT object in turns (``ops.sampling.group_balanced_priority`` over the matched
    GT), not uniformly, so an object with few good proposals (a thin bar) gets as many
    foreground slots as one that many proposals fit (a disc), as far as it has candidates.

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
      With ``num_classes = C`` (``roi.cls_loss = "sigmoid"``) also, per class:
      class_labels: (B, R, C) bool, slot r is positive for class c >= 1 when it is a sampled
      foreground and its IoU with some valid GT of class c is ``>= fg_iou`` (column 0 is
      False): a RoI can be positive for several classes, never for none if it is foreground,
      and the class of ``labels`` is always one of them; class_box_targets: (B, R, C, 4)
      ``encode(the class-c GT of highest IoU, roi)`` where class_labels, else 0 (on the
      ``labels`` class that is ``box_targets``).
    """
    proposals = jnp.asarray(proposals, jnp.float32)
    gt_boxes = jnp.asarray(gt_boxes, jnp.float32)
    gt_valid = jnp.asarray(gt_valid, bool)
    cand_boxes = jnp.concatenate([proposals, gt_boxes], axis=1)  # (B, P+M, 4)
    cand_valid = jnp.concatenate([jnp.asarray(proposal_valid, bool), gt_valid], axis=1)
    iou = box_ops.pairwise_iou(cand_boxes, gt_boxes, cand_valid, gt_valid, xp=jnp)
    max_iou = jnp.max(iou, axis=-1)
    matched = jnp.argmax(iou, axis=-1).astype(jnp.int32)
    any_gt = jnp.any(gt_valid, axis=-1, keepdims=True)
    fg = cand_valid & any_gt & (max_iou >= fg_iou)
    bg = cand_valid & ~fg & (max_iou < bg_iou_hi) & (max_iou >= bg_iou_lo)

    keys = jax.random.split(key, proposals.shape[0])
    if balance_fg:
        idx, is_pos, valid = jax.vmap(sampling.sample_indices,
                                      in_axes=(0, 0, 0, None, None, 0))(
            keys, fg, bg, num_samples, fg_fraction, matched)
    else:
        idx, is_pos, valid = jax.vmap(sampling.sample_indices, in_axes=(0, 0, 0, None, None))(
            keys, fg, bg, num_samples, fg_fraction)
    rois = _gather_rows(cand_boxes, idx)
    matched_gt = _gather_rows(matched, idx)
    is_fg = is_pos & valid
    cls = _gather_rows(jnp.asarray(gt_classes, jnp.int32), matched_gt)
    labels = jnp.where(is_fg, cls, 0).astype(jnp.int32)
    box_targets = box_ops.encode(_gather_rows(gt_boxes, matched_gt), rois, stds, xp=jnp)
    box_targets = jnp.where(is_fg[..., None], box_targets, 0.0)
    out = dict(rois=rois, roi_valid=valid, labels=labels, box_targets=box_targets,
               matched_gt=matched_gt, is_fg=is_fg, max_iou=_gather_rows(max_iou, idx),
               source=idx)
    if num_classes is not None:
        out.update(_per_class_roi_targets(_gather_rows(iou, idx), is_fg, gt_boxes, gt_classes,
                                          gt_valid, rois, num_classes, fg_iou, stds))
    return out


def _per_class_roi_targets(iou, is_fg, gt_boxes, gt_classes, gt_valid, rois, num_classes,
                           fg_iou, stds):
    """``roi_targets``'s class_labels and class_box_targets from the sampled slots' IoU
    (B, R, M) with the GT boxes (0 for invalid GT)."""
    cls = jnp.asarray(gt_classes, jnp.int32)
    of_class = (cls[:, :, None] == jnp.arange(num_classes)[None, None, :]) & gt_valid[..., None]
    # (B, R, M, C): the IoU with each GT where the GT is of class c, else -1.
    iou_c = jnp.where(of_class[:, None], iou[..., None], -1.0)
    best = jnp.argmax(iou_c, axis=2).astype(jnp.int32)                       # (B, R, C)
    best_iou = jnp.max(iou_c, axis=2)
    labels = is_fg[..., None] & (best_iou >= fg_iou) & (jnp.arange(num_classes) >= 1)
    matched = _gather_rows(gt_boxes, best)                                   # (B, R, C, 4)
    deltas = box_ops.encode(matched, rois[:, :, None, :], stds, xp=jnp)
    return dict(class_labels=labels,
                class_box_targets=jnp.where(labels[..., None], deltas, 0.0))


# --------------------------------------------------------------------------------------------
# Grasps


def grasp_match(rois, matched_gt, roi_is_fg, gt_grasps, grasp_owner, grasp_valid, grid=7, k=4,
                angles=None):
    """Which GT grasps each oriented anchor of each RoI matches.

    An anchor of a foreground RoI matches a valid GT grasp owned by the RoI's matched object when
    the grasp centre lies in the anchor's cell and ``|angle_difference(theta_gt, theta_a)| <=
    90 / k``. Cells are the ``grid x grid`` division of the RoI with half-open intervals
    ``[x1 + i cw, x1 + (i + 1) cw)`` (a centre on a cell boundary belongs to the cell to its
    right/below; a centre outside ``[x1, x2) x [y1, y2)`` matches nothing).

    Args:
      rois: (B, F, 4); matched_gt: (B, F) int32 object slot; roi_is_fg: (B, F) bool.
      gt_grasps: (B, G, 5); grasp_owner: (B, G) int32 object slot; grasp_valid: (B, G) bool.
    Returns:
      (B, F, grid * grid * k, G) bool, anchors ordered (iy, ix, a) as ``ops.anchors``.
    """
    if angles is None:
        angles = anchor_ops.default_grasp_angles(k)
    rois = jnp.asarray(rois, jnp.float32)
    g = jnp.asarray(gt_grasps, jnp.float32)
    bsz, f = rois.shape[:2]
    n_g = g.shape[1]
    owner_ok = (jnp.asarray(roi_is_fg, bool)[:, :, None]
                & jnp.asarray(grasp_valid, bool)[:, None, :]
                & (jnp.asarray(grasp_owner)[:, None, :] == jnp.asarray(matched_gt)[:, :, None]))

    x1, y1 = rois[..., 0:1], rois[..., 1:2]  # (B, F, 1)
    cw = (rois[..., 2:3] - x1) / grid
    ch = (rois[..., 3:4] - y1) / grid
    pos_ok = (cw > 0) & (ch > 0)
    cw = jnp.where(pos_ok, cw, 1.0)
    ch = jnp.where(pos_ok, ch, 1.0)
    ix = jnp.floor((g[:, None, :, 0] - x1) / cw)  # (B, F, G)
    iy = jnp.floor((g[:, None, :, 1] - y1) / ch)
    in_roi = pos_ok & (ix >= 0) & (ix < grid) & (iy >= 0) & (iy < grid)
    cell = (jnp.clip(iy, 0, grid - 1) * grid + jnp.clip(ix, 0, grid - 1)).astype(jnp.int32)
    cell_hit = (cell[:, :, None, :] == jnp.arange(grid * grid)[None, None, :, None])
    cell_hit = cell_hit & (in_roi & owner_ok)[:, :, None, :]  # (B, F, grid*grid, G)

    ang = jnp.asarray(angles, jnp.float32)
    dth = grasp_ops.angle_difference(g[:, :, 4][:, None, :], ang[None, :, None], xp=jnp)
    ang_ok = jnp.abs(dth) <= 90.0 / k  # (B, k, G)
    match = cell_hit[:, :, :, None, :] & ang_ok[:, None, None, :, :]
    return match.reshape(bsz, f, grid * grid * k, n_g)


def grasp_targets(rois, matched_gt, roi_is_fg, gt_grasps, grasp_owner, grasp_valid, grid=7,
                  k=4, anchor_size=12.0, std=0.4, angles=None):
    """Oriented-anchor targets of the grasp head (paper Eq. 1, matching of SPEC section 3).

    Matching as :func:`grasp_match`. An anchor with several matching GT grasps gets the MEAN of
    their Eq. 1 deltas ``grasps.encode(gt, anchor, k, std)``; this is computed exactly as the
    encoding of the "mean grasp" (mean centre, geometric-mean sizes, anchor angle plus the mean
    wrapped angle difference), which needs no (B, F, K, G, 5) tensor.

    Args:
      rois: (B, F, 4) x1y1x2y2 (e.g. the first F = int(R * fg_fraction) slots of
        :func:`roi_targets`); matched_gt: (B, F) int32; roi_is_fg: (B, F) bool (background or
        padding RoIs get no positives).
      gt_grasps: (B, G, 5); grasp_owner: (B, G) int32; grasp_valid: (B, G) bool.
      grid, k, anchor_size, angles: the anchors (``ops.anchors.grasp_anchors``); std: Eq. 1 std.
    Returns dict, K = grid * grid * k:
      positive: (B, F, K) bool; deltas: (B, F, K, 5) mean target deltas, zero where not positive;
      anchors: (B, F, K, 5); num_matches: (B, F, K) int32.
    """
    if angles is None:
        angles = anchor_ops.default_grasp_angles(k)
    rois = jnp.asarray(rois, jnp.float32)
    g = jnp.asarray(gt_grasps, jnp.float32)
    anchors = anchor_ops.grasp_anchors(rois, grid, k, anchor_size, angles, xp=jnp)
    match = grasp_match(rois, matched_gt, roi_is_fg, g, grasp_owner, grasp_valid, grid, k,
                        angles)
    wgt = match.astype(jnp.float32)  # (B, F, K, G)
    n = jnp.sum(wgt, axis=-1)
    positive = n > 0
    denom = jnp.maximum(n, 1.0)

    def mean_of(v):  # v: (B, G) -> (B, F, K)
        return jnp.einsum("bfkg,bg->bfk", wgt, v) / denom

    cx = mean_of(g[..., 0])
    cy = mean_of(g[..., 1])
    log_w = mean_of(jnp.log(jnp.maximum(g[..., 2], 1e-6)))
    log_h = mean_of(jnp.log(jnp.maximum(g[..., 3], 1e-6)))
    ang = jnp.asarray(angles, jnp.float32)
    dth = grasp_ops.angle_difference(g[:, :, 4][:, None, :], ang[None, :, None], xp=jnp)  # B,k,G
    bsz, f, kk = n.shape
    wgt_a = wgt.reshape(bsz, f, kk // k, k, -1)
    mean_dth = (jnp.einsum("bfcag,bag->bfca", wgt_a, dth).reshape(bsz, f, kk) / denom)
    mean_grasp = jnp.stack(
        [cx, cy, jnp.exp(log_w), jnp.exp(log_h), anchors[..., 4] + mean_dth], axis=-1)
    deltas = grasp_ops.encode(mean_grasp, anchors, k, std, xp=jnp)
    deltas = jnp.where(positive[..., None], deltas, 0.0)
    return dict(positive=positive, deltas=deltas, anchors=anchors,
                num_matches=n.astype(jnp.int32))


# --------------------------------------------------------------------------------------------
# Relations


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
    labels = jnp.where(pair_valid, jnp.asarray(gt_relations, jnp.int32), rel_labels.NONE)
    return labels.astype(jnp.int32), pair_valid


def _mask_planes(masks, m: int):
    """The packed object masks (B, H, W) uint16 (bit k: object slot k's full mask) ->
    (B, H, W, M) int32 0/1, one plane per slot."""
    bits = jnp.right_shift(masks[..., None].astype(jnp.int32), jnp.arange(m, dtype=jnp.int32))
    return jnp.bitwise_and(bits, 1)


def _lies_under(gt_relations, gt_valid):
    """(B, M, M) bool: object k lies under object j (``relations[k, j] == PARENT``), both
    valid."""
    v = jnp.asarray(gt_valid, bool)
    return (gt_relations == rel_labels.PARENT) & v[:, :, None] & v[:, None, :]


def object_mask_targets(masks, boxes, owner, gt_valid, gt_relations, size: int):
    """Full and visible mask targets of GT objects on given boxes (their own, or RoIs).

    Args:
      masks: (B, Hc, Wc) uint16, bit k set where object slot k's full mask lies (the batch's
        ``masks``, ``data.object_masks``); only the bits of the M slots are read.
      boxes: (B, R, 4) the boxes the targets are cut from (canvas pixels).
      owner: (B, R) int32, the GT slot each box stands for (``arange(D)`` for the first D GT
        boxes themselves, ``matched_gt`` for foreground RoIs).
      gt_valid: (B, M) bool; gt_relations: (B, M, M) int32 (``relations[k, j] == PARENT``:
        object k lies under object j).
      size: S, the grid of ``heads.ObjectMaskHead`` (2 x the RoI pool size).
    Returns:
      (B, R, S, S, 2) float32 in [0, 1]: channel 0 the owner's full mask, channel 1 its visible
      part, each the average of 2 x 2 samples per cell of the box (RoIAlign, ``aligned``: the
      pixel square [x, x + 1) holds the pixel's bit). Visible = full x the product over every
      valid object j that the owner lies under of (1 - j's full mask), all sampled on the same
      box, so only the objects on top hide it. Boxes whose owner is not valid are all zero.
    """
    m = gt_valid.shape[1]
    planes = _mask_planes(masks, m).astype(jnp.float32)                      # (B, H, W, M)
    crops = roi_align_gather(planes, jax.lax.stop_gradient(boxes.astype(jnp.float32)),
                             output_size=size, spatial_scale=1.0, sampling_ratio=2,
                             aligned=True)                                   # (B, R, S, S, M)
    own = jax.nn.one_hot(owner, m, dtype=jnp.float32)                        # (B, R, M)
    full = jnp.einsum("brpqm,brm->brpq", crops, own)
    v = jnp.asarray(gt_valid, bool)
    owner_valid = jnp.take_along_axis(v, owner, axis=1)                      # (B, R)
    above = _gather_rows(_lies_under(gt_relations, v), owner)               # (B, R, M)
    cover = jnp.where(above[:, :, None, None, :], crops, 0.0)
    visible = full * jnp.prod(1.0 - cover, axis=-1)
    out = jnp.stack([full, visible], axis=-1)
    return jnp.where(owner_valid[:, :, None, None, None], out, 0.0)


def semantic_targets(masks, classes, gt_valid, gt_relations, image_size, stride: int):
    """The class of the object seen at each cell of a stride-``stride`` grid
    (``model.semantic``).

    Args:
      masks: (B, Hc, Wc) uint16, bit k set where object slot k's full mask lies (the batch's
        ``masks``, ``data.object_masks``); only the bits of the M slots are read.
      classes: (B, M) int32 class ids (0 background); gt_valid: (B, M) bool;
      gt_relations: (B, M, M) int32 (``relations[k, j] == PARENT``: object k lies under j);
      image_size: (B, 2) int32 valid (h, w) of each image in the canvas;
      stride: canvas pixels per cell (Hc and Wc are multiples of it).
    Returns:
      labels (B, Hc/stride, Wc/stride) int32: at cell (y, x) the canvas pixel
      (stride y + stride // 2, stride x + stride // 2) is read; its label is the class of the
      valid object whose full mask holds it and that lies under none of the other valid
      objects holding it (the one seen there), 0 where no object holds it (several such
      objects, from inconsistent relations: the highest slot);
      valid (same shape) bool: the read pixel lies inside the image (not the padding).
    """
    m = gt_valid.shape[1]
    o = stride // 2
    sub = masks[:, o::stride, o::stride]                                    # (B, h, w)
    v = jnp.asarray(gt_valid, bool)
    bits = _mask_planes(sub, m).astype(bool) & v[:, None, None, :]          # (B, h, w, M)
    above = _lies_under(gt_relations, v)                                    # k under j
    hidden = jnp.einsum("byxj,bkj->byxk", bits.astype(jnp.float32),
                        above.astype(jnp.float32)) > 0
    seen = bits & ~hidden
    top = m - 1 - jnp.argmax(seen[..., ::-1], axis=-1)                     # highest seen slot
    cls = jnp.take_along_axis(jnp.asarray(classes, jnp.int32)[:, None, :],
                              top.reshape(top.shape[0], 1, -1), axis=2).reshape(top.shape)
    labels = jnp.where(jnp.any(seen, axis=-1), cls, 0)
    h, w = sub.shape[1:]
    ys = o + stride * jnp.arange(h)
    xs = o + stride * jnp.arange(w)
    hw = jnp.asarray(image_size, jnp.int32)
    valid = (ys[None, :, None] < hw[:, 0, None, None]) & (xs[None, None, :] < hw[:, 1, None, None])
    return labels.astype(jnp.int32), valid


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
    labels = jnp.where(pair_valid, labels, rel_labels.NONE).astype(jnp.int32)
    return labels, pair_valid


# --------------------------------------------------------------------------------------------
# Duplicate detections (model.dedup)


def greedy_match(det_boxes, det_classes, det_valid, gt_boxes, gt_classes, gt_valid,
                 iou_threshold=0.5):
    """The evaluation's one-to-one matching (``evaluation.relations.match_detections``), batched.

    Detections in the given order (by score) each take the not-yet-taken valid GT of their
    class with the highest IoU, when that IoU is ``> iou_threshold``.

    Args: det_boxes (B, D, 4), det_classes (B, D), det_valid (B, D) bool; gt_boxes (B, M, 4),
      gt_classes (B, M), gt_valid (B, M) bool.
    Returns: matched_gt (B, D) int32, the GT slot or -1.
    """
    iou = box_ops.pairwise_iou(jnp.asarray(det_boxes, jnp.float32),
                               jnp.asarray(gt_boxes, jnp.float32),
                               jnp.asarray(det_valid, bool), jnp.asarray(gt_valid, bool), xp=jnp)
    return _greedy_match_on_iou(iou, det_classes, det_valid, gt_classes, gt_valid,
                                iou_threshold)


def _greedy_match_on_iou(iou, det_classes, det_valid, gt_classes, gt_valid, iou_threshold):
    """:func:`greedy_match` given the detections' IoU with the GT boxes (B, D, M)."""
    same = jnp.asarray(det_classes)[:, :, None] == jnp.asarray(gt_classes)[:, None, :]
    ok = same & jnp.asarray(det_valid, bool)[:, :, None] & jnp.asarray(gt_valid, bool)[:, None]
    iou = jnp.where(ok, iou, -1.0)
    d = iou.shape[1]

    def one(iou_img):
        def body(i, carry):
            taken, out = carry
            row = jnp.where(taken, -1.0, iou_img[i])
            j = jnp.argmax(row)
            hit = row[j] > iou_threshold
            taken = taken.at[j].set(taken[j] | hit)
            return taken, out.at[i].set(jnp.where(hit, j, -1))

        init = (jnp.zeros(iou_img.shape[1], bool), jnp.full((d,), -1, jnp.int32))
        return jax.lax.fori_loop(0, d, body, init)[1]

    return jax.vmap(one)(iou).astype(jnp.int32)


def duplicate_targets(det_boxes, det_classes, det_valid, gt_boxes, gt_classes, gt_valid,
                      match_iou=0.5, label_iou=0.3):
    """Labels of ordered detection pairs for ``model.dedup`` (``model/dedup.py``).

    With the matching of :func:`greedy_match` (the evaluation's): (i, j), i < j (i scored
    higher), is a duplicate pair when i matched a GT, j matched none, and j's highest-IoU
    valid GT of any class is i's GT with IoU ``> label_iou``.

    Returns: labels (B, D, D) bool; pair_valid (B, D, D) bool: i < j, both valid.
    """
    det_valid = jnp.asarray(det_valid, bool)
    iou = box_ops.pairwise_iou(jnp.asarray(det_boxes, jnp.float32),
                               jnp.asarray(gt_boxes, jnp.float32),
                               det_valid, jnp.asarray(gt_valid, bool), xp=jnp)
    matched = _greedy_match_on_iou(iou, det_classes, det_valid, gt_classes, gt_valid, match_iou)
    best = jnp.argmax(iou, axis=-1).astype(jnp.int32)
    near = jnp.max(iou, axis=-1) > label_iou
    tp = matched >= 0
    labels = (tp[:, :, None] & ~tp[:, None, :] & near[:, None, :]
              & (best[:, None, :] == matched[:, :, None]))
    pair_valid = candidate_pairs(det_valid)
    return labels & pair_valid, pair_valid
