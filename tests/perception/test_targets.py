"""The perception heads' training targets (``perception/rpn.py``, ``detection.py``,
``grasp.py``) against NumPy loop transcriptions and hand-made scenes, py-faster-rcnn's "+1"
labels, and every head's target function (the relation head's too) compiling once. The
relation head's own targets: tests/reasoning/test_relation.py."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.geometry import boxes as box_ops
from mtgrasp_jax.geometry import grasps as grasp_ops
from mtgrasp_jax.geometry.boxes import PY_FASTER_RCNN
from mtgrasp_jax.ops import anchors as anchor_ops
from mtgrasp_jax.perception import detection, grasp, rpn
from mtgrasp_jax.reasoning import relation

# ---------------------------------------------------------------------------------------------
# NumPy loop transcriptions


def _iou(a, b):
    iw = max(min(a[2], b[2]) - max(a[0], b[0]), 0.0)
    ih = max(min(a[3], b[3]) - max(a[1], b[1]), 0.0)
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _rpn_candidates_loop(anchors, gt, valid, h, w, pos_thr=0.7, neg_thr=0.3, top_k=0,
                         border=0.0):
    n_a, n_g = len(anchors), len(gt)
    inside = np.array([border < 0 or (a[0] >= -border and a[1] >= -border
                                      and a[2] <= w + border and a[3] <= h + border)
                       for a in anchors])
    iou = np.zeros((n_a, n_g))
    for i in range(n_a):
        for j in range(n_g):
            if valid[j]:
                iou[i, j] = _iou(anchors[i], gt[j])
    max_iou = iou.max(1) if n_g else np.zeros(n_a)
    pos = inside & (max_iou >= pos_thr)
    for j in range(n_g):
        if not valid[j]:
            continue
        best = max((iou[i, j] for i in range(n_a) if inside[i]), default=0.0)
        if best <= 0:
            continue
        for i in range(n_a):
            if inside[i] and iou[i, j] == best:
                pos[i] = True
    for j in range(n_g):   # positive_top_k: the k best inside anchors of each GT (ties kept)
        if not valid[j] or not top_k:
            continue
        ranked = sorted((iou[i, j] for i in range(n_a) if inside[i]), reverse=True)
        kth = ranked[top_k - 1] if len(ranked) >= top_k else -1.0
        for i in range(n_a):
            if inside[i] and iou[i, j] >= kth and iou[i, j] >= neg_thr:
                pos[i] = True
    neg = inside & ~pos & (max_iou < neg_thr)
    return inside, pos, neg, max_iou


def _grasp_targets_loop(rois, matched, fg, grasps, owner, gvalid, grid, k, size, std):
    angles = -90.0 + (np.arange(k) + 0.5) * 180.0 / k
    n_f = len(rois)
    pos = np.zeros((n_f, grid * grid * k), bool)
    deltas = np.zeros((n_f, grid * grid * k, 5))
    for f in range(n_f):
        x1, y1, x2, y2 = rois[f]
        cw, ch = (x2 - x1) / grid, (y2 - y1) / grid
        for iy in range(grid):
            for ix in range(grid):
                for a in range(k):
                    anchor = np.array([x1 + (ix + 0.5) * cw, y1 + (iy + 0.5) * ch, size, size,
                                       angles[a]])
                    ds = []
                    for g in range(len(grasps)):
                        cx, cy, th = grasps[g][0], grasps[g][1], grasps[g][4]
                        if not (fg[f] and gvalid[g] and owner[g] == matched[f]):
                            continue
                        if not (x1 + ix * cw <= cx < x1 + (ix + 1) * cw):
                            continue
                        if not (y1 + iy * ch <= cy < y1 + (iy + 1) * ch):
                            continue
                        d = (th - angles[a] + 90.0) % 180.0 - 90.0
                        d = d + 180.0 if d <= -90.0 else d
                        if abs(d) > 90.0 / k:
                            continue
                        ds.append(grasp_ops.encode(np.asarray(grasps[g], np.float64), anchor,
                                                   k, std))
                    i = (iy * grid + ix) * k + a
                    if ds:
                        pos[f, i] = True
                        deltas[f, i] = np.mean(ds, axis=0)
    return pos, deltas


def _random_boxes(rng, shape, lo, hi, min_size, max_size):
    xy = rng.uniform(lo, hi, shape + (2,))
    wh = rng.uniform(min_size, max_size, shape + (2,))
    return np.concatenate([xy, xy + wh], -1).astype(np.float32)


def _jit(fn, **kwargs):
    return jax.jit(functools.partial(fn, **kwargs))


def _cands(convention=box_ops.CONTINUOUS, **rule):
    """rpn_label_candidates under the labelling ``rule`` (AnchorLabelling's fields), jitted."""
    return _jit(rpn.rpn_label_candidates, rule=rpn.AnchorLabelling(**rule), convention=convention)


def _count_traces(fn):
    count = [0]

    def wrapped(*args):
        count[0] += 1
        return fn(*args)

    return jax.jit(wrapped), count


# ---------------------------------------------------------------------------------------------
# RPN


def _rpn_scene():
    anchors = np.array([
        [10, 10, 50, 50],   # 0: IoU 1 with GT0 -> positive
        [12, 10, 52, 50],   # 1: IoU 0.905 with GT0 -> positive (image 0); crosses w=50 (image 1)
        [60, 60, 90, 90],   # 2: IoU 0 -> negative
        [-1, 10, 49, 50],   # 3: IoU 0.76 with GT0 but crosses the left border -> ignored
        [10, 10, 30, 50],   # 4: IoU 0.5 -> neither
        [60, 10, 90, 40],   # 5: IoU 0.6 with GT1, its best (tied) -> positive
        [58, 10, 88, 40],   # 6: IoU 0.538 with GT1 -> neither
        [65, 0, 95, 30],    # 7: IoU 0.6 with GT1, tied best -> positive
        [85, 85, 105, 105],  # 8: only anchor touching GT2, crosses border -> ignored
    ], np.float32)
    gt = np.array([[[10, 10, 50, 50], [60, 10, 95, 30], [90, 90, 100, 100], [60, 60, 90, 90]]],
                  np.float32)
    gt = np.repeat(gt, 2, 0)
    valid = np.array([[True, True, True, False]] * 2)  # slot 3 is padding on top of anchor 2
    size = np.array([[100, 100], [100, 50]], np.int32)
    return anchors, gt, valid, size


def test_rpn_candidates_hand_made():
    anchors, gt, valid, size = _rpn_scene()
    c = jax.tree.map(np.asarray, _jit(rpn.rpn_label_candidates)(anchors, gt, valid, size))
    np.testing.assert_array_equal(c["inside"][0], [1, 1, 1, 0, 1, 1, 1, 1, 0])
    np.testing.assert_array_equal(np.flatnonzero(c["positive"][0]), [0, 1, 5, 7])
    np.testing.assert_array_equal(np.flatnonzero(c["negative"][0]), [2])
    # image 1 is 50 px wide: anchors 1, 5, 6, 7 cross its right border
    np.testing.assert_array_equal(c["inside"][1], [1, 0, 0, 0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(np.flatnonzero(c["positive"][1]), [0])
    np.testing.assert_array_equal(np.flatnonzero(c["negative"][1]), [])
    # anchor 4 (IoU exactly 0.5 with GT0) is the best inside anchor of nothing: ignored
    assert c["max_iou"][0, 4] == np.float32(0.5)
    np.testing.assert_array_equal(c["matched_gt"][0, [0, 1, 5, 7]], [0, 0, 1, 1])


def test_rpn_candidates_at_exactly_the_thresholds():
    """IoU exactly positive_iou makes a positive even when the anchor is not a GT's best;
    exactly negative_iou is not a negative (``>= positive_iou``, ``< negative_iou``). Against
    GT [10, 10, 50, 50] (area 1600): [10, 10, 38, 50] has IoU 1120 / 1600 = 0.7 and
    [10, 10, 22, 50] has 480 / 1600 = 0.3 (float32 division gives float32(0.7), float32(0.3)),
    beside the GT's best anchor at IoU 1."""
    anchors = np.array([
        [10, 10, 50, 50],   # 0: IoU 1, the GT's best -> positive
        [10, 10, 38, 50],   # 1: IoU exactly 0.7, not the best -> positive
        [10, 10, 22, 50],   # 2: IoU exactly 0.3 -> neither positive nor negative
        [10, 10, 21, 50],   # 3: IoU 0.275 -> negative
        [10, 10, 37, 50],   # 4: IoU 0.675 -> neither
    ], np.float32)
    gt = np.array([[[10, 10, 50, 50]]], np.float32)
    valid = np.array([[True]])
    size = np.array([[100, 100]], np.int32)
    c = jax.tree.map(np.asarray, _jit(rpn.rpn_label_candidates)(anchors, gt, valid, size))
    assert c["max_iou"][0, 1] == np.float32(0.7) and c["max_iou"][0, 2] == np.float32(0.3)
    np.testing.assert_array_equal(np.flatnonzero(c["positive"][0]), [0, 1])
    np.testing.assert_array_equal(np.flatnonzero(c["negative"][0]), [3])
    # the same anchors at thresholds just past them flip to the other side
    c = jax.tree.map(np.asarray, _cands(positive_iou=0.7001,
                                      negative_iou=0.3001)(anchors, gt, valid, size))
    np.testing.assert_array_equal(np.flatnonzero(c["positive"][0]), [0])
    np.testing.assert_array_equal(np.flatnonzero(c["negative"][0]), [2, 3])


def test_rpn_candidates_allowed_border_hand_made():
    """allowed_border 1 lets anchor 3 (1 px over the left edge, IoU 0.76) in; a negative
    border labels every anchor, so GT2 gets its only anchor (8) as a positive, and on the
    50 px wide image 1 the anchors over its right edge are labelled by their IoU."""
    anchors, gt, valid, size = _rpn_scene()
    one = jax.tree.map(np.asarray, _cands(allowed_border=1.0)(
        anchors, gt, valid, size))
    np.testing.assert_array_equal(one["inside"][0], [1, 1, 1, 1, 1, 1, 1, 1, 0])
    np.testing.assert_array_equal(np.flatnonzero(one["positive"][0]), [0, 1, 3, 5, 7])
    every = jax.tree.map(np.asarray, _cands(allowed_border=-1.0)(
        anchors, gt, valid, size))
    assert every["inside"].all()
    np.testing.assert_array_equal(np.flatnonzero(every["positive"][0]), [0, 1, 3, 5, 7, 8])
    np.testing.assert_array_equal(np.flatnonzero(every["negative"][0]), [2])
    np.testing.assert_array_equal(every["positive"], every["positive"][[0, 0]])
    np.testing.assert_array_equal(every["matched_gt"][0, [3, 8]], [0, 2])


def _near_best_or_kth(anchors, gt, valid, inside, k, tol=1e-5):
    """(A,) bool: anchors whose IoU with some valid GT is within ``tol`` of that GT's best or
    k-th inside IoU. Shapes whose anchors all contain a small GT tie exactly in real numbers,
    so float32 (the function) and float64 (the loop) can break such ties differently."""
    iou = np.array([[_iou(a, g) if v else 0.0 for g, v in zip(gt, valid, strict=True)]
                    for a in anchors])
    near = np.zeros(len(anchors), bool)
    for j in np.flatnonzero(valid):
        ranked = np.sort(iou[inside, j])[::-1]
        for ref in ranked[[0, min(k, len(ranked)) - 1]]:
            near |= inside & (np.abs(iou[:, j] - ref) < tol)
    return near


def test_rpn_candidates_allowed_border_vs_loop_on_random_boxes():
    anchors, gt, valid, size = _random_rpn_scene(7)
    a64 = anchors.astype(np.float64)
    for border in (8.0, -1.0):
        c = jax.tree.map(np.asarray, _cands(allowed_border=border,
                                          positive_top_k=4)(anchors, gt, valid, size))
        plain = _cands(positive_top_k=4)(anchors, gt, valid, size)
        assert c["inside"].sum() > np.asarray(plain["inside"]).sum()
        for i in range(len(gt)):
            g64 = gt[i].astype(np.float64)
            inside, pos, neg, _ = _rpn_candidates_loop(a64, g64, valid[i], size[i, 0],
                                                       size[i, 1], top_k=4, border=border)
            np.testing.assert_array_equal(c["inside"][i], inside)
            assert pos.sum() > 0
            near = _near_best_or_kth(a64, g64, valid[i], inside, 4)
            for got, want in ((c["positive"][i], pos), (c["negative"][i], neg)):
                differ = got != want
                assert near[differ].all() and (got & want).sum() >= 0.5 * want.sum()


def test_rpn_candidates_top_k_hand_made():
    """positive_top_k = 3: GT0's third anchor (4, IoU 0.5) and GT1's (6, 0.538) become
    positives; anchor 3 (outside) stays ignored, GT2 (no inside anchor) still makes none."""
    anchors, gt, valid, size = _rpn_scene()
    c = jax.tree.map(np.asarray, _cands(positive_top_k=3)(
        anchors, gt, valid, size))
    np.testing.assert_array_equal(np.flatnonzero(c["positive"][0]), [0, 1, 4, 5, 6, 7])
    np.testing.assert_array_equal(np.flatnonzero(c["negative"][0]), [2])
    # image 1 (50 px wide) has two inside anchors: both of GT0's, none for GT1
    np.testing.assert_array_equal(np.flatnonzero(c["positive"][1]), [0, 4])
    np.testing.assert_array_equal(c["matched_gt"][0, [4, 6]], [0, 1])
    # top_k_min_iou 0.52: anchor 4 (IoU 0.5) is left out, anchor 6 (0.538) stays
    floor = jax.tree.map(np.asarray, _cands(positive_top_k=3,
                                          top_k_min_iou=0.52)(anchors, gt, valid, size))
    np.testing.assert_array_equal(np.flatnonzero(floor["positive"][0]), [0, 1, 5, 6, 7])
    # k = 1 is the paper's rule (the best anchor of each GT is already positive)
    one = jax.tree.map(np.asarray, _cands(positive_top_k=1)(
        anchors, gt, valid, size))
    plain = jax.tree.map(np.asarray, _jit(rpn.rpn_label_candidates)(anchors, gt, valid, size))
    np.testing.assert_array_equal(one["positive"], plain["positive"])


def _random_rpn_scene(seed, b=3, m=5):
    """Random GT boxes on a 96 x 128 canvas: anchors (A, 4), gt (b, m, 4), valid (b, m),
    image sizes (b, 2)."""
    rng = np.random.default_rng(seed)
    anchors = anchor_ops.rpn_anchors(6, 8, stride=16, scales=(2, 4, 8))  # canvas 96 x 128
    gt = _random_boxes(rng, (b, m), 0, 80, 10, 60)
    valid = rng.uniform(size=(b, m)) < 0.7
    size = np.stack([rng.integers(60, 97, b), rng.integers(80, 129, b)], -1).astype(np.int32)
    return anchors, gt, valid, size


def test_rpn_candidates_top_k_vs_loop_on_random_boxes():
    anchors, gt, valid, size = _random_rpn_scene(4)
    b = len(gt)
    for k in (2, 6):
        c = jax.tree.map(np.asarray, _cands(positive_top_k=k)(
            anchors, gt, valid, size))
        plain = _jit(rpn.rpn_label_candidates)(anchors, gt, valid, size)
        assert c["positive"].sum() > np.asarray(plain["positive"]).sum()
        for i in range(b):
            inside, pos, neg, _ = _rpn_candidates_loop(anchors.astype(np.float64),
                                                       gt[i].astype(np.float64), valid[i],
                                                       size[i, 0], size[i, 1], top_k=k)
            np.testing.assert_array_equal(c["positive"][i], pos)
            np.testing.assert_array_equal(c["negative"][i], neg)


def test_rpn_targets_hand_made():
    anchors, gt, valid, size = _rpn_scene()
    t = jax.tree.map(np.asarray, _jit(rpn.rpn_targets, rule=rpn.AnchorLabelling(num_samples=16))(
        jax.random.key(0), anchors, gt, valid, size))
    np.testing.assert_array_equal(t["labels"][0], [1, 1, 0, -1, -1, 1, -1, 1, -1])
    np.testing.assert_array_equal(t["labels"][1], [1, -1, -1, -1, -1, -1, -1, -1, -1])
    np.testing.assert_allclose(t["deltas"][0, 0], 0, atol=1e-6)
    np.testing.assert_allclose(t["deltas"][0, 1], box_ops.encode(gt[0, 0], anchors[1]),
                               rtol=1e-5)
    assert (t["deltas"][t["labels"] != 1] == 0).all()


def test_rpn_candidates_vs_loop_and_sampling_counts():
    anchors, gt, valid, size = _random_rpn_scene(0)
    b = len(gt)
    valid[2] = False  # an image without objects
    fn = jax.jit(functools.partial(rpn.rpn_targets,
                                   rule=rpn.AnchorLabelling(num_samples=32, positive_fraction=0.5)))
    t = jax.tree.map(np.asarray, fn(jax.random.key(1), anchors, gt, valid, size))
    for i in range(b):
        inside, pos, neg, max_iou = _rpn_candidates_loop(anchors.astype(np.float64),
                                                         gt[i].astype(np.float64), valid[i],
                                                         size[i, 0], size[i, 1])
        np.testing.assert_array_equal(t["inside"][i], inside)
        np.testing.assert_array_equal(t["positive"][i], pos)
        np.testing.assert_array_equal(t["negative"][i], neg)
        np.testing.assert_allclose(t["max_iou"][i], max_iou, atol=1e-5)
        lab = t["labels"][i]
        n_fg = min(pos.sum(), 16)
        assert (lab == 1).sum() == n_fg
        assert (lab == 0).sum() == min(neg.sum(), 32 - n_fg)
        assert pos[lab == 1].all() and neg[lab == 0].all()
        fg = lab == 1
        ref = box_ops.encode(gt[i][t["matched_gt"][i][fg]], anchors[fg])
        np.testing.assert_allclose(t["deltas"][i][fg], ref, rtol=1e-4, atol=1e-5)
    assert t["positive"][:2].any() and not t["positive"][2].any()


# ---------------------------------------------------------------------------------------------
# RoIs


def test_roi_targets_hand_made():
    gt = np.array([[[10, 10, 50, 50], [60, 60, 90, 80], [0, 0, 5, 5]]], np.float32)
    cls = np.array([[3, 7, 9]], np.int32)
    gvalid = np.array([[True, True, False]])
    props = np.array([[
        [12, 12, 52, 52],   # IoU 0.82 with GT0 -> fg, class 3
        [30, 10, 70, 50],   # IoU 0.33 with GT0 -> bg
        [60, 60, 90, 80],   # exactly GT1, but padding -> never chosen
        [200, 200, 220, 220],  # IoU 0 -> bg
        [0, 0, 5, 5],       # the invalid GT's box: bg (IoU 0 with valid GT)
    ]], np.float32)
    pvalid = np.array([[True, True, False, True, True]])
    t = jax.tree.map(np.asarray, _jit(detection.roi_targets, rule=detection.RoISampling(8, .5))(
        jax.random.key(0), props, pvalid, gt, cls, gvalid))
    # candidates: 5 proposals then 3 GT boxes; fg = {0, GT0 (5), GT1 (6)}, bg = {1, 3, 4}
    src = t["source"][0]
    np.testing.assert_array_equal(t["roi_valid"][0], [1, 1, 1, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(t["is_fg"][0], [1, 1, 1, 0, 0, 0, 0, 0])
    assert set(src[:3]) == {0, 5, 6} and set(src[3:6]) == {1, 3, 4}
    for r in range(6):
        s = src[r]
        box = np.concatenate([props[0], gt[0]])[s]
        np.testing.assert_array_equal(t["rois"][0, r], box)
        if s in (0, 5):
            assert t["labels"][0, r] == 3 and t["matched_gt"][0, r] == 0
        elif s == 6:
            assert t["labels"][0, r] == 7 and t["matched_gt"][0, r] == 1
            np.testing.assert_allclose(t["box_targets"][0, r], 0, atol=1e-6)
        else:
            assert t["labels"][0, r] == 0
            np.testing.assert_array_equal(t["box_targets"][0, r], 0)
        if s == 0:
            np.testing.assert_allclose(
                t["box_targets"][0, r],
                box_ops.encode(gt[0, 0], props[0, 0], (0.1, 0.1, 0.2, 0.2)), rtol=1e-5)


def test_roi_targets_random_gt_appended_and_counts():
    rng = np.random.default_rng(5)
    b, p, m = 2, 40, 4
    gt = _random_boxes(rng, (b, m), 0, 200, 20, 80)
    cls = rng.integers(1, 10, (b, m)).astype(np.int32)
    gvalid = np.array([[True, True, True, False], [True, False, True, True]])
    props = np.concatenate([_random_boxes(rng, (b, p // 2), 0, 200, 10, 100),
                            gt[:, rng.integers(0, m, p // 2)]
                            + rng.normal(0, 6, (b, p // 2, 4)).astype(np.float32)], 1)
    pvalid = rng.uniform(size=(b, p)) < 0.8
    stds = (0.1, 0.1, 0.2, 0.2)
    fn = jax.jit(functools.partial(detection.roi_targets, rule=detection.RoISampling(64, 0.5)))
    t = jax.tree.map(np.asarray, fn(jax.random.key(3), props, pvalid, gt, cls, gvalid))
    for i in range(b):
        cand = np.concatenate([props[i], gt[i]])
        cvalid = np.concatenate([pvalid[i], gvalid[i]])
        iou = np.zeros((len(cand), m))
        for u in range(len(cand)):
            for j in range(m):
                if cvalid[u] and gvalid[i, j]:
                    iou[u, j] = _iou(cand[u], gt[i, j])
        mx, am = iou.max(1), iou.argmax(1)
        fg = cvalid & (mx >= 0.5)
        bg = cvalid & (mx < 0.5)
        n_fg = min(fg.sum(), 32)
        n_bg = min(bg.sum(), 64 - n_fg)
        src, isfg, ok = t["source"][i], t["is_fg"][i], t["roi_valid"][i]
        assert isfg.sum() == n_fg and ok.sum() == n_fg + n_bg
        np.testing.assert_array_equal(isfg, np.arange(64) < n_fg)
        assert fg[src[isfg]].all() and bg[src[ok & ~isfg]].all()
        # every valid GT (appended after the P proposals) is a fg candidate, sampled here
        for j in np.flatnonzero(gvalid[i]):
            assert fg[p + j]
            r = np.flatnonzero(src[:n_fg] == p + j)
            assert len(r) == 1
            assert t["matched_gt"][i, r[0]] == j and t["labels"][i, r[0]] == cls[i, j]
        for j in np.flatnonzero(~gvalid[i]):
            assert not (ok & (src == p + j)).any()
        np.testing.assert_array_equal(t["labels"][i][isfg], cls[i][am[src[isfg]]])
        np.testing.assert_array_equal(t["labels"][i][~isfg], 0)
        np.testing.assert_allclose(t["max_iou"][i][ok], mx[src[ok]], atol=1e-5)
        ref = box_ops.encode(gt[i][am[src[isfg]]], cand[src[isfg]], stds)
        np.testing.assert_allclose(t["box_targets"][i][isfg], ref, rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(t["rois"][i][ok], cand[src[ok]])


# ---------------------------------------------------------------------------------------------
# Grasps


def _grasp_scene():
    # RoI [0, 70] x [0, 70], grid 7 -> 10 px cells; anchors -67.5, -22.5, 22.5, 67.5
    rois = np.array([[[0, 0, 70, 70], [0, 0, 70, 70], [0, 0, 70, 70]]], np.float32)
    matched = np.array([[1, 1, 0]], np.int32)
    fg = np.array([[True, False, True]])  # RoI 1 is background
    grasps = np.array([[
        [15, 25, 20, 8, 0.0],     # 0: cell (2, 1); |0 -+ 22.5| = 22.5 -> anchors a=1 and a=2
        [15, 25, 30, 10, 10.0],   # 1: cell (2, 1); a=2 only (12.5; 32.5 to a=1)
        [45, 55, 20, 8, 90.0],    # 2: cell (5, 4); 22.5 to a=3 and, wrapped, to a=0
        [45, 15, 20, 8, 89.0],    # 3: cell (1, 4); a=3 (21.5); -67.5 is 156.5 = -23.5 wrapped
        [45, 5, 20, 8, -89.0],    # 4: cell (0, 4); a=0 (-21.5); 67.5 is 23.5 wrapped -> no
        [55, 45, 20, 8, 0.0],     # 5: owned by object 0 -> only RoI 2 (cell (4, 5))
        [70, 35, 20, 8, 0.0],     # 6: x on the RoI's right edge: outside (half-open)
        [30, 35, 20, 8, -45.0],   # 7: x on the boundary of cells 2|3 -> cell (3, 3); a=0, a=1
        [-1, 10, 20, 8, 0.0],     # 8: outside the RoI
        [15, 25, 20, 8, 0.0],     # 9: padding
    ]], np.float32)
    owner = np.array([[1, 1, 1, 1, 1, 0, 1, 1, 1, 1]], np.int32)
    gvalid = np.array([[True] * 9 + [False]])
    return rois, matched, fg, grasps, owner, gvalid


def _aidx(iy, ix, a, grid=7, k=4):
    return (iy * grid + ix) * k + a


def test_grasp_targets_hand_made():
    rois, matched, fg, grasps, owner, gvalid = _grasp_scene()
    fn = _jit(grasp.grasp_targets, anchors=grasp.GraspAnchors(7, 4, size=12.0, std=0.4))
    t = jax.tree.map(np.asarray, fn(rois, matched, fg, grasps, owner, gvalid))
    expect = {  # anchor index -> matching GT grasps, for RoI 0 (object 1)
        _aidx(2, 1, 1): [0], _aidx(2, 1, 2): [0, 1],
        _aidx(5, 4, 3): [2], _aidx(5, 4, 0): [2],
        _aidx(1, 4, 3): [3], _aidx(0, 4, 0): [4],
        _aidx(3, 3, 0): [7], _aidx(3, 3, 1): [7],
    }
    assert t["positive"].shape == (1, 3, 196)
    np.testing.assert_array_equal(np.flatnonzero(t["positive"][0, 0]), sorted(expect))
    anchors = t["anchors"][0, 0]
    for i, gs in expect.items():
        assert t["num_matches"][0, 0, i] == len(gs)
        ref = np.mean([grasp_ops.encode(grasps[0, g].astype(np.float64), anchors[i], 4, 0.4)
                       for g in gs], axis=0)
        np.testing.assert_allclose(t["deltas"][0, 0, i], ref, rtol=1e-5, atol=1e-5)
    # the mean of two matches, written out: grasps 0 and 1 at anchor (15, 25, 12, 12, 22.5)
    two = t["deltas"][0, 0, _aidx(2, 1, 2)]
    dw = 0.5 * (np.log(20 / 12) + np.log(30 / 12))
    dh = 0.5 * (np.log(8 / 12) + np.log(10 / 12))
    dth = 0.5 * ((0 - 22.5) + (10 - 22.5)) / 22.5
    np.testing.assert_allclose(two, np.array([0, 0, dw, dh, dth]) / 0.4, rtol=1e-5, atol=1e-6)
    # the wrapped match: grasp 2 (90 deg) vs anchor -67.5: difference -22.5 -> dtheta -1 / std
    assert t["deltas"][0, 0, _aidx(5, 4, 0), 4] == np.float32(-1.0 / 0.4)
    # background RoI: nothing; RoI 2 (object 0): only grasp 5, cell (4, 5), a = 1, 2 (|0-22.5|)
    assert not t["positive"][0, 1].any() and (t["deltas"][0, 1] == 0).all()
    np.testing.assert_array_equal(np.flatnonzero(t["positive"][0, 2]),
                                  [_aidx(4, 5, 1), _aidx(4, 5, 2)])
    assert (t["deltas"][~t["positive"]] == 0).all()


def test_grasp_targets_vs_loop_random():
    rng = np.random.default_rng(7)
    b, f, g, m, grid, k = 2, 4, 60, 3, 3, 4
    rois = _random_boxes(rng, (b, f), 0, 40, 20, 50)
    matched = rng.integers(0, m, (b, f)).astype(np.int32)
    fg = rng.uniform(size=(b, f)) < 0.8
    grasps = np.concatenate([rng.uniform(0, 60, (b, g, 2)), rng.uniform(5, 40, (b, g, 2)),
                             rng.uniform(-89.9, 90, (b, g, 1))], -1).astype(np.float32)
    owner = rng.integers(0, m, (b, g)).astype(np.int32)
    gvalid = rng.uniform(size=(b, g)) < 0.9
    fn = jax.jit(functools.partial(grasp.grasp_targets,
                                   anchors=grasp.GraspAnchors(grid, k, size=24.0, std=0.4)))
    t = jax.tree.map(np.asarray, fn(rois, matched, fg, grasps, owner, gvalid))
    total = 0
    for i in range(b):
        pos, deltas = _grasp_targets_loop(rois[i].astype(np.float64), matched[i], fg[i],
                                          grasps[i].astype(np.float64), owner[i], gvalid[i],
                                          grid, k, 24.0, 0.4)
        np.testing.assert_array_equal(t["positive"][i], pos)
        np.testing.assert_allclose(t["deltas"][i], deltas, rtol=1e-4, atol=1e-4)
        total += pos.sum()
    assert total > 20
    assert (t["num_matches"] > 1).any()


# ---------------------------------------------------------------------------------------------
# Compile once


def test_target_functions_compile_once():
    rng = np.random.default_rng(11)
    anchors = anchor_ops.rpn_anchors(4, 5, scales=(1, 2))
    b, m, g, p = 2, 4, 12, 10

    def scene():
        gt = _random_boxes(rng, (b, m), 0, 40, 10, 40)
        return dict(
            gt=gt, cls=rng.integers(1, 5, (b, m)).astype(np.int32),
            valid=rng.uniform(size=(b, m)) < 0.8,
            size=np.array([[64, 80], [60, 70]], np.int32),
            props=_random_boxes(rng, (b, p), 0, 40, 5, 40), pvalid=rng.uniform(size=(b, p)) < .9,
            grasps=np.concatenate([rng.uniform(0, 60, (b, g, 4)), rng.uniform(-80, 80, (b, g, 1))],
                                  -1).astype(np.float32),
            owner=rng.integers(0, m, (b, g)).astype(np.int32), gvalid=rng.uniform(size=(b, g)) < .9,
            rel=rng.integers(0, 3, (b, m, m)).astype(np.int32))

    rpn_fn, c1 = _count_traces(functools.partial(rpn.rpn_targets,
                                                 rule=rpn.AnchorLabelling(num_samples=16)))
    roi, c2 = _count_traces(functools.partial(detection.roi_targets,
                                              rule=detection.RoISampling(8)))
    grasp_fn, c3 = _count_traces(functools.partial(grasp.grasp_targets,
                                                   anchors=grasp.GraspAnchors(3, 4)))
    rel, c4 = _count_traces(relation.relation_targets_for_detections)
    for seed in range(2):
        s = scene()
        key = jax.random.key(seed)
        jax.block_until_ready(rpn_fn(key, anchors, s["gt"], s["valid"], s["size"]))
        rt = roi(key, s["props"], s["pvalid"], s["gt"], s["cls"], s["valid"])
        jax.block_until_ready(grasp_fn(rt["rois"][:, :2], rt["matched_gt"][:, :2],
                                    rt["is_fg"][:, :2], jnp.asarray(s["grasps"]), s["owner"],
                                    s["gvalid"]))
        jax.block_until_ready(rel(s["props"][:, :5], s["cls"][:, :1].repeat(5, 1),
                                  s["pvalid"][:, :5], s["gt"], s["cls"], s["valid"], s["rel"]))
    assert (c1[0], c2[0], c3[0], c4[0]) == (1, 1, 1, 1)


def _py_faster_rcnn_overlaps(anchors, gt):
    """py-faster-rcnn's ``bbox_overlaps`` (inclusive "+1" sizes), transcribed as loops."""
    out = np.zeros((len(anchors), len(gt)))
    for i, a in enumerate(anchors):
        area_a = (a[2] - a[0] + 1) * (a[3] - a[1] + 1)
        for j, g in enumerate(gt):
            iw = min(a[2], g[2]) - max(a[0], g[0]) + 1
            ih = min(a[3], g[3]) - max(a[1], g[1]) + 1
            if iw > 0 and ih > 0:
                inter = iw * ih
                out[i, j] = inter / (area_a + (g[2] - g[0] + 1) * (g[3] - g[1] + 1) - inter)
    return out


def test_rpn_and_roi_labels_with_plus_one_are_py_faster_rcnns():
    """plus_one: ``anchor_target_layer``'s inside rule (x1 >= 0, y1 >= 0, x2 < w, y2 < h)
    and "+1" overlaps for the anchor labels; ``proposal_target_layer``'s "+1" overlaps for the
    RoI foreground / background split; on py-faster-rcnn anchors (integer and half-pixel
    corners, some exactly on the image's edge) and random integer GT boxes."""
    rng = np.random.default_rng(11)
    anchors = anchor_ops.rpn_anchors_py_faster_rcnn(6, 8, stride=16, base_size=16,
                                                    scales=(2, 4), ratios=(0.5, 1.0, 2.0))
    h, w = 95, 125   # the valid image: some anchors end exactly on its edge
    on_edge = (anchors[:, 2] == w) | (anchors[:, 3] == h)
    x1 = rng.integers(0, 85, (2, 4))
    y1 = rng.integers(0, 58, (2, 4))
    gt = np.stack([x1, y1, x1 + rng.integers(8, 38, (2, 4)), y1 + rng.integers(8, 36, (2, 4))],
                  -1).astype(np.float32)
    valid = np.array([[True, True, True, False], [True, True, False, False]])
    size = np.array([[h, w], [h, w]], np.int32)
    c = jax.tree.map(np.asarray, _cands(convention=PY_FASTER_RCNN)(
        anchors, gt, valid, size))
    inside = ((anchors[:, 0] >= 0) & (anchors[:, 1] >= 0) & (anchors[:, 2] < w)
              & (anchors[:, 3] < h))
    assert on_edge.any() and not inside[on_edge].any()
    plain = np.asarray(_jit(rpn.rpn_label_candidates)(anchors, gt, valid, size)["inside"][0])
    assert plain[on_edge].any()   # the continuous rule counts x2 == w as inside
    for i in range(2):
        np.testing.assert_array_equal(c["inside"][i], inside)
        ref = _py_faster_rcnn_overlaps(anchors.astype(np.float64), gt[i][valid[i]])
        np.testing.assert_allclose(c["max_iou"][i], ref.max(1), rtol=1e-5, atol=1e-6)
        gt_best = ref[inside].max(0)   # each GT's best inside anchors are positive too
        best = (np.isclose(ref, gt_best, rtol=1e-6, atol=0) & (gt_best > 0)).any(1)
        pos = inside & ((ref.max(1) >= 0.7) | best)
        np.testing.assert_array_equal(c["positive"][i], pos)
        np.testing.assert_array_equal(c["negative"][i], inside & ~pos & (ref.max(1) < 0.3))

    props = np.concatenate([gt + rng.normal(0, 6, gt.shape), anchors[None, :40].repeat(2, 0)],
                           1).astype(np.float32)
    pvalid = np.ones(props.shape[:2], bool)
    classes = np.ones((2, 4), np.int32)
    t = jax.tree.map(np.asarray, _jit(detection.roi_targets, rule=detection.RoISampling(64),
                                      convention=PY_FASTER_RCNN)(
        jax.random.PRNGKey(0), props, pvalid, gt, classes, valid))
    for i in range(2):
        cand = np.concatenate([props[i], gt[i]]).astype(np.float64)
        ref = _py_faster_rcnn_overlaps(cand, gt[i][valid[i]]).max(1)
        src = t["source"][i][t["roi_valid"][i]]
        np.testing.assert_allclose(t["max_iou"][i][t["roi_valid"][i]], ref[src], rtol=1e-5,
                                   atol=1e-6)
        np.testing.assert_array_equal(t["is_fg"][i][t["roi_valid"][i]], ref[src] >= 0.5)
