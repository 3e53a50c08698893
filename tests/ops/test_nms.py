"""Padded NMS and class-wise NMS against plain NumPy greedy loops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.ops.nms import class_wise_nms, nms

METHODS = ("greedy", "matrix")
_nms_jit = jax.jit(nms, static_argnames=("max_output", "pre_nms_top_k", "method"))
_cw_jit = jax.jit(class_wise_nms, static_argnames=("max_output", "method"))


def _iou_one(box, boxes):
    iw = np.maximum(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0)
    ih = np.maximum(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0)
    inter = iw * ih
    area = lambda b: np.maximum(b[..., 2] - b[..., 0], 0) * np.maximum(b[..., 3] - b[..., 1], 0)
    union = area(box) + area(boxes) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0)


def nms_reference(boxes, scores, iou_threshold, max_output, valid=None, pre_nms_top_k=None):
    """Textbook greedy NMS: sort, keep the best, drop what overlaps it, repeat."""
    boxes = np.asarray(boxes, np.float32)
    idx = [i for i in np.argsort(-np.asarray(scores), kind="stable")
           if valid is None or valid[i]]
    if pre_nms_top_k is not None:
        idx = idx[:pre_nms_top_k]
    keep = []
    while idx and len(keep) < max_output:
        best, rest = idx[0], np.asarray(idx[1:], int)
        keep.append(best)
        if len(rest) == 0:
            break
        idx = list(rest[_iou_one(boxes[best], boxes[rest]) <= iou_threshold])
    return keep


def class_wise_reference(boxes, scores, iou_threshold, max_output, score_threshold, valid=None):
    """Per-class loop of nms_reference, then the best max_output over all classes."""
    n, c = scores.shape
    dets = []
    for cls in range(1, c):
        cand = scores[:, cls] > score_threshold
        if valid is not None:
            cand &= valid
        for i in nms_reference(boxes[:, cls], scores[:, cls], iou_threshold, n, valid=cand):
            dets.append((-scores[i, cls], i, cls))
    dets.sort()
    return [(i, cls, -s) for s, i, cls in dets[:max_output]]


def _random_boxes(rng, n, extent=100.0, size=(2.0, 40.0)):
    xy = rng.uniform(0, extent, (n, 2))
    wh = rng.uniform(*size, (n, 2))
    return np.concatenate([xy, xy + wh], 1).astype(np.float32)


def _check(boxes, scores, thr, max_output, valid=None, pre_nms_top_k=None):
    expected = nms_reference(boxes, scores, thr, max_output, valid, pre_nms_top_k)
    if valid is None:  # always pass a mask, so that one compiled function serves many cases
        valid = np.ones(len(boxes), bool)
    for method in METHODS:
        idx, ok = _nms_jit(jnp.asarray(boxes), jnp.asarray(scores), thr, max_output,
                           jnp.asarray(valid), pre_nms_top_k, method=method)
        idx, ok = np.asarray(idx), np.asarray(ok)
        assert idx.shape == (max_output,) and idx.dtype == np.int32 and ok.dtype == bool
        assert ok.sum() == len(expected), method
        assert ok[:len(expected)].all(), method  # valid slots first
        np.testing.assert_array_equal(idx[:len(expected)], expected, err_msg=method)
        np.testing.assert_array_equal(idx[len(expected):], 0)  # padding index


@pytest.mark.parametrize("seed", range(3))
def test_nms_random(seed):
    rng = np.random.default_rng(seed)
    n = 300
    boxes = _random_boxes(rng, n, size=[(2.0, 20.0), (2.0, 40.0), (10.0, 80.0)][seed])
    scores = rng.permutation(n).astype(np.float32) / n  # distinct
    thr = [0.3, 0.5, 0.7][seed]
    _check(boxes, scores, thr, 100)
    valid = rng.random(n) < 0.7
    _check(boxes, scores, thr, 30, valid=valid)
    _check(boxes, scores, thr, 30, valid=valid, pre_nms_top_k=100)
    if seed == 0:  # valid=None is the same as all valid
        for method in METHODS:
            a = _nms_jit(jnp.asarray(boxes), jnp.asarray(scores), thr, 30, method=method)
            b = _nms_jit(jnp.asarray(boxes), jnp.asarray(scores), thr, 30,
                         jnp.ones(n, bool), method=method)
            np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))


def test_nms_special_cases():
    rng = np.random.default_rng(7)
    n = 64
    scores = rng.permutation(n).astype(np.float32)
    # All overlapping (nearly identical boxes): exactly one survives.
    same = np.tile([[10.0, 10.0, 50.0, 50.0]], (n, 1)) + rng.uniform(0, 0.5, (n, 4))
    _check(same.astype(np.float32), scores, 0.5, 20)
    # No overlap (a grid of disjoint boxes): all survive, capped at max_output.
    g = np.arange(8) * 20.0
    gx, gy = np.meshgrid(g, g)
    grid = np.stack([gx.ravel(), gy.ravel(), gx.ravel() + 10, gy.ravel() + 10], 1)
    _check(grid.astype(np.float32), scores, 0.5, 20)
    _check(grid.astype(np.float32), scores, 0.5, 100)  # fewer boxes than max_output
    # Fewer valid boxes than max_output, and invalid boxes with the highest scores.
    valid = np.zeros(n, bool)
    valid[rng.choice(n, 5, replace=False)] = True
    _check(grid.astype(np.float32), scores, 0.5, 20, valid=valid)
    # No valid box at all.
    _check(grid.astype(np.float32), scores, 0.5, 20, valid=np.zeros(n, bool))
    # Degenerate (zero-area) boxes have IoU 0 with everything: never suppress, never suppressed.
    flat = grid.copy()
    flat[:, 3] = flat[:, 1]
    _check(flat.astype(np.float32), scores, 0.1, 100)


def test_nms_vmap_matches_per_image():
    rng = np.random.default_rng(11)
    boxes = np.stack([_random_boxes(rng, 120) for _ in range(3)])
    scores = np.stack([rng.permutation(120).astype(np.float32) for _ in range(3)])
    valid = rng.random((3, 120)) < 0.8
    for method in METHODS:
        batched = jax.jit(jax.vmap(
            lambda b, s, v, method=method: nms(b, s, 0.6, 40, v, pre_nms_top_k=100,
                                               method=method)))
        idx, ok = batched(jnp.asarray(boxes), jnp.asarray(scores), jnp.asarray(valid))
        for i in range(3):
            expected = nms_reference(boxes[i], scores[i], 0.6, 40, valid[i], 100)
            assert int(ok[i].sum()) == len(expected)
            np.testing.assert_array_equal(np.asarray(idx[i])[:len(expected)], expected)


@pytest.mark.parametrize("seed", range(3))
def test_class_wise_nms_random(seed):
    rng = np.random.default_rng(100 + seed)
    n, c = [40, 80, 120][seed], [3, 6, 32][seed]
    # Class-specific boxes: jitter of a per-row box, so classes overlap across rows and columns.
    base = _random_boxes(rng, n)
    boxes = (base[:, None, :] + rng.normal(0, 3.0, (n, c, 4))).astype(np.float32)
    scores = rng.dirichlet(np.ones(c), n).astype(np.float32)  # distinct almost surely
    valid = rng.random(n) < 0.9
    max_output, thr, score_thr = [10, 30, 100][seed], [0.3, 0.5, 0.4][seed], 0.05
    expected = class_wise_reference(boxes, scores, thr, max_output, score_thr, valid)
    for method in METHODS:
        idx, cls, sc, ok = _cw_jit(jnp.asarray(boxes), jnp.asarray(scores), thr, max_output,
                                   score_thr, jnp.asarray(valid), method=method)
        m = len(expected)
        assert int(np.asarray(ok).sum()) == m
        np.testing.assert_array_equal(np.asarray(idx)[:m], [e[0] for e in expected])
        np.testing.assert_array_equal(np.asarray(cls)[:m], [e[1] for e in expected])
        np.testing.assert_allclose(np.asarray(sc)[:m], [e[2] for e in expected])
        assert (np.asarray(cls)[m:] == 0).all() and (np.asarray(idx)[m:] == 0).all()
        assert (np.asarray(cls)[:m] >= 1).all()  # background never output


def test_class_wise_same_box_different_classes_both_kept():
    boxes = jnp.tile(jnp.array([[[0.0, 0.0, 10.0, 10.0]]]), (2, 3, 1))  # (2 rows, 3 classes)
    scores = jnp.array([[0.1, 0.5, 0.4], [0.1, 0.3, 0.6]])
    idx, cls, sc, ok = class_wise_nms(boxes, scores, 0.5, 4, 0.05)
    # Class 2: rows 1 (0.6) and 0 (0.4) identical -> keep row 1. Class 1: keep row 0 (0.5).
    np.testing.assert_array_equal(np.asarray(ok), [True, True, False, False])
    np.testing.assert_array_equal(np.asarray(idx)[:2], [1, 0])
    np.testing.assert_array_equal(np.asarray(cls)[:2], [2, 1])
    np.testing.assert_allclose(np.asarray(sc)[:2], [0.6, 0.5])


def test_nms_compiles_once_for_same_shapes():
    traces = []

    def fn(b, s, v):
        traces.append(1)
        return nms(b, s, 0.5, 10, v, pre_nms_top_k=30)

    jitted = jax.jit(fn)
    rng = np.random.default_rng(0)
    for _ in range(3):
        b = jnp.asarray(_random_boxes(rng, 50))
        s = jnp.asarray(rng.random(50), jnp.float32)
        v = jnp.asarray(rng.random(50) < 0.5)
        jax.block_until_ready(jitted(b, s, v))
    assert len(traces) == 1
    assert jitted._cache_size() == 1


def test_iou_exactly_at_the_threshold_is_not_suppressed():
    """Suppression needs IoU > threshold (torchvision's rule): [0,0,10,10] and [0,0,10,20] have
    IoU exactly 0.5 (100 / 200, exact in float32), so at 0.5 both are kept, by both methods, and
    just below 0.5 the lower-scored one goes."""
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 20]], np.float32)
    valid = np.ones(2, bool)
    for scores, order in (([0.9, 0.8], [0, 1]), ([0.8, 0.9], [1, 0])):
        scores = np.asarray(scores, np.float32)
        for method in METHODS:
            idx, ok = _nms_jit(jnp.asarray(boxes), jnp.asarray(scores), 0.5, 4,
                               jnp.asarray(valid), method=method)
            np.testing.assert_array_equal(np.asarray(ok), [1, 1, 0, 0], err_msg=method)
            np.testing.assert_array_equal(np.asarray(idx)[:2], order, err_msg=method)
            idx, ok = _nms_jit(jnp.asarray(boxes), jnp.asarray(scores), 0.49, 4,
                               jnp.asarray(valid), method=method)
            np.testing.assert_array_equal(np.asarray(ok), [1, 0, 0, 0], err_msg=method)
            assert int(idx[0]) == order[0]
        # class-wise NMS follows the same rule within a class
        cw_boxes = np.repeat(boxes[:, None], 2, 1)          # (2 rows, 2 classes: bg + 1)
        cw_scores = np.stack([np.zeros(2, np.float32), scores], 1)
        for method in METHODS:
            idx, cls, _, ok = _cw_jit(jnp.asarray(cw_boxes), jnp.asarray(cw_scores), 0.5, 4,
                                      0.05, method=method)
            np.testing.assert_array_equal(np.asarray(ok), [1, 1, 0, 0], err_msg=method)
            np.testing.assert_array_equal(np.asarray(idx)[:2], order, err_msg=method)
