"""py-faster-rcnn's "+1" box arithmetic (``geometry.boxes.*_plus_one``, ``PY_FASTER_RCNN``,
``ops.nms(convention=PY_FASTER_RCNN)``) against loop transcriptions of the authors'
``bbox_transform_inv``, ``clip_boxes`` and CUDA NMS (devIoU + the greedy keep loop of
``nms_gpu``), on random boxes and hand-worked cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.geometry import boxes as box_ops
from mtgrasp_jax.ops.nms import class_wise_nms, nms

f32 = np.float32
METHODS = ("greedy", "matrix")
_nms_jit = jax.jit(nms, static_argnames=("max_output", "pre_nms_top_k", "method", "convention"))
_cw_jit = jax.jit(class_wise_nms, static_argnames=("max_output", "method", "convention"))
P1 = box_ops.PY_FASTER_RCNN


def _dev_iou(a, b):
    """nms_cuda_kernel.cu devIoU, float32 scalar by scalar."""
    left, right = max(a[0], b[0]), min(a[2], b[2])
    top, bottom = max(a[1], b[1]), min(a[3], b[3])
    width, height = max(right - left + f32(1), f32(0)), max(bottom - top + f32(1), f32(0))
    inter = width * height
    sa = (a[2] - a[0] + f32(1)) * (a[3] - a[1] + f32(1))
    sb = (b[2] - b[0] + f32(1)) * (b[3] - b[1] + f32(1))
    return inter / (sa + sb - inter)


def _bbox_transform_inv(box, delta):
    """rpn/bbox_transform.py bbox_transform_inv for one box, float32 op by op."""
    w = box[2] - box[0] + f32(1.0)
    h = box[3] - box[1] + f32(1.0)
    cx = box[0] + f32(0.5) * w
    cy = box[1] + f32(0.5) * h
    px = delta[0] * w + cx
    py = delta[1] * h + cy
    pw = np.exp(delta[2]) * w
    ph = np.exp(delta[3]) * h
    return [px - f32(0.5) * pw, py - f32(0.5) * ph, px + f32(0.5) * pw, py + f32(0.5) * ph]


def _clip_boxes(box, height, width):
    """clip_boxes: every coordinate clamped to [0, size - 1]."""
    lim = [width - 1, height - 1, width - 1, height - 1]
    return [min(max(v, f32(0)), f32(m)) for v, m in zip(box, lim, strict=True)]


def _nms_loop(boxes, scores, thresh, max_output, valid=None):
    """The authors' NMS on score-sorted boxes: keep i unless a kept box has devIoU > thresh."""
    order = [i for i in np.argsort(-scores, kind="stable") if valid is None or valid[i]]
    keep = []
    for i in order:
        if len(keep) == max_output:
            break
        if all(_dev_iou(boxes[k], boxes[i]) <= thresh for k in keep):
            keep.append(i)
    return keep


def _random_boxes(rng, n, integer=False, size=60.0):
    xy = rng.uniform(0, 100, (n, 2))
    wh = rng.uniform(0, size, (n, 2))
    b = np.concatenate([xy, xy + wh], -1)
    return (np.round(b) if integer else b).astype(np.float32)


# --- IoU and areas ---------------------------------------------------------------------------

def test_hand_worked_iou():
    # [0, 0, 9, 9] is 10 x 10 = 100 pixels, [0, 0, 9, 19] 10 x 20 = 200; they share 100:
    # 100 / (100 + 200 - 100) = 0.5. Without "+1": 81 / 171 = 0.4737.
    a = np.array([[0, 0, 9, 9]], np.float32)
    b = np.array([[0, 0, 9, 19], [10, 0, 19, 9], [9, 9, 20, 20]], np.float32)
    # [10, 0, 19, 9] touches a's last column: inter width 9 - 10 + 1 = 0 -> 0.
    # [9, 9, 20, 20] shares the single pixel (9, 9): 1 / (100 + 144 - 1) = 1 / 243.
    for xp in (np, jnp):
        got = np.asarray(box_ops.pairwise_iou_plus_one(xp.asarray(a), xp.asarray(b), xp=xp))
        np.testing.assert_allclose(got, [[0.5, 0.0, 1 / 243]], rtol=1e-7)
    np.testing.assert_allclose(box_ops.pairwise_iou(a, b)[0, 0], 81 / 171, rtol=1e-6)
    np.testing.assert_array_equal(box_ops.area_plus_one(b), [200, 100, 144])


def test_iou_matches_dev_iou_on_random_boxes():
    rng = np.random.default_rng(0)
    for integer in (False, True):
        a, b = _random_boxes(rng, 30, integer), _random_boxes(rng, 20, integer)
        want = np.array([[_dev_iou(x, y) for y in b] for x in a], np.float32)
        np.testing.assert_array_equal(box_ops.pairwise_iou_plus_one(a, b), want)
        got = jax.jit(lambda p, q: box_ops.pairwise_iou_plus_one(p, q, xp=jnp))(a, b)
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6, atol=0)


def test_iou_valid_masks_and_batches():
    rng = np.random.default_rng(1)
    a, b = _random_boxes(rng, 6).reshape(2, 3, 4), _random_boxes(rng, 8).reshape(2, 4, 4)
    va, vb = np.array([[1, 0, 1], [1, 1, 0]], bool), np.array([[1, 1, 0, 1], [0, 1, 1, 1]], bool)
    got = box_ops.pairwise_iou_plus_one(a, b, va, vb)
    assert got.shape == (2, 3, 4)
    for i in range(2):
        want = box_ops.pairwise_iou_plus_one(a[i], b[i]) * va[i][:, None] * vb[i][None, :]
        np.testing.assert_array_equal(got[i], want)


# --- decode and clip -------------------------------------------------------------------------

def test_hand_worked_decode():
    # Zero deltas: w = x2 - x1 + 1, centre x1 + w / 2, out [centre - w / 2, centre + w / 2]
    # = [x1, x1 + w] = [x1, x2 + 1] (likewise y).
    anchors = np.array([[-56, -56, 71, 71], [3, 4, 10.5, 20]], np.float32)
    for xp in (np, jnp):
        got = box_ops.decode_plus_one(xp.zeros((2, 4), xp.float32), xp.asarray(anchors), xp=xp)
        np.testing.assert_array_equal(np.asarray(got), [[-56, -56, 72, 72], [3, 4, 11.5, 21]])
    # [-56, -56, 71, 71] (128 x 128, centre 8, 8) with (0.1, -0.2, log 2, 0):
    # cx' = 0.1 * 128 + 8 = 20.8, w' = 256 -> x [20.8 - 128, 20.8 + 128] = [-107.2, 148.8];
    # cy' = -0.2 * 128 + 8 = -17.6, h' = 128 -> y [-81.6, 46.4].
    d = np.array([[0.1, -0.2, np.log(2.0), 0.0]], np.float32)
    got = box_ops.decode_plus_one(d, anchors[:1])
    np.testing.assert_allclose(got, [[-107.2, -81.6, 148.8, 46.4]], rtol=1e-6)
    # stds scale the deltas first: (1, -2, log 2 / 0.2, 0) * (0.1, 0.1, 0.2, 0.2) is the same.
    got = box_ops.decode_plus_one(np.array([[1.0, -2.0, np.log(2.0) / 0.2, 0.0]], np.float32),
                                  anchors[:1], stds=(0.1, 0.1, 0.2, 0.2))
    np.testing.assert_allclose(got, [[-107.2, -81.6, 148.8, 46.4]], rtol=1e-6)
    # No clamp on dw: exp(10) * 128 wide (the continuous decode clamps dw at log(1000 / 16)).
    big = box_ops.decode_plus_one(np.array([[0, 0, 10.0, 0]], np.float32), anchors[:1])
    np.testing.assert_allclose(big[0, 2] - big[0, 0], np.exp(10.0) * 128, rtol=1e-6)


def test_decode_matches_bbox_transform_inv_on_random_boxes():
    rng = np.random.default_rng(2)
    anchors = _random_boxes(rng, 50)
    deltas = rng.normal(0, 1.5, (50, 4)).astype(np.float32)
    want = np.array([_bbox_transform_inv(a, d) for a, d in zip(anchors, deltas, strict=True)],
                    np.float32)
    np.testing.assert_array_equal(box_ops.decode_plus_one(deltas, anchors), want)
    got = jax.jit(lambda d, a: box_ops.decode_plus_one(d, a, xp=jnp))(deltas, anchors)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-4)
    # broadcasting: one anchor set, a batch of deltas
    got = box_ops.decode_plus_one(np.stack([deltas, deltas]), anchors)
    np.testing.assert_array_equal(got, np.stack([want, want]))


def test_clip_matches_clip_boxes():
    # Hand-worked: [-5, 3, 900, 700] in a 600 x 800 image -> [0, 3, 799, 599].
    np.testing.assert_array_equal(
        box_ops.clip_to_image_plus_one(np.array([-5, 3, 900, 700], np.float32), 600, 800),
        [0, 3, 799, 599])
    rng = np.random.default_rng(3)
    b = rng.uniform(-100, 900, (40, 4)).astype(np.float32)
    want = np.array([_clip_boxes(x, 600, 800) for x in b], np.float32)
    np.testing.assert_array_equal(box_ops.clip_to_image_plus_one(b, 600, 800), want)
    got = box_ops.clip_to_image_plus_one(jnp.asarray(b), 600, 800, xp=jnp)
    np.testing.assert_array_equal(np.asarray(got), want)
    # per-image sizes broadcast like clip_to_image
    hw = np.array([[600.0], [300.0]], np.float32)
    got = box_ops.clip_to_image_plus_one(b.reshape(2, 20, 4), hw, hw + 200)
    np.testing.assert_array_equal(got[1], [_clip_boxes(x, 300, 500) for x in b[20:]])


# --- NMS -------------------------------------------------------------------------------------

@pytest.mark.parametrize("method", METHODS)
def test_hand_worked_nms(method):
    # IoU("+1") of the two boxes is 0.5 (test_hand_worked_iou), without "+1" 0.4737.
    # threshold 0.49: the "+1" NMS drops box 1 (0.5 > 0.49), the default keeps it;
    # threshold 0.5: both keep it (suppression needs IoU > 0.5).
    b = jnp.asarray([[0, 0, 9, 9], [0, 0, 9, 19]], jnp.float32)
    s = jnp.asarray([0.9, 0.8])
    for thresh, conv, kept in [(0.49, P1, 1), (0.49, box_ops.CONTINUOUS, 2), (0.5, P1, 2)]:
        _, keep = _nms_jit(b, s, thresh, max_output=2, method=method, convention=conv)
        assert int(np.sum(np.asarray(keep))) == kept, (thresh, conv)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("integer", [False, True])
def test_nms_matches_the_authors_loop(method, integer):
    rng = np.random.default_rng(4 + integer)
    for trial in range(4):
        n = 60
        b = _random_boxes(rng, n, integer, size=30.0)
        s = rng.uniform(size=n).astype(np.float32)
        valid = rng.uniform(size=n) > 0.2
        for thresh in (0.3, 0.5, 0.7):
            idx, keep = _nms_jit(b, s, thresh, max_output=40, valid=valid, method=method,
                                 convention=P1)
            got = np.asarray(idx)[np.asarray(keep)].tolist()
            assert got == _nms_loop(b, s, np.float32(thresh), 40, valid), (trial, thresh)


@pytest.mark.parametrize("method", METHODS)
def test_class_wise_nms_matches_per_class_loops(method):
    rng = np.random.default_rng(7)
    n, c = 40, 4
    b = np.stack([_random_boxes(rng, n, True, 25.0) for _ in range(c)], 1)   # (n, c, 4)
    s = rng.uniform(size=(n, c)).astype(np.float32)
    valid = rng.uniform(size=n) > 0.1
    idx, cls, score, keep = _cw_jit(b, s, 0.3, max_output=50, score_threshold=0.2,
                                    valid=valid, method=method, convention=P1)
    dets = []
    for k in range(1, c):
        cand = valid & (s[:, k] > 0.2)
        for i in _nms_loop(b[:, k], s[:, k], np.float32(0.3), n, cand):
            dets.append((-s[i, k], i, k))
    dets = sorted(dets)[:50]
    keep = np.asarray(keep)
    assert np.asarray(idx)[keep].tolist() == [i for _, i, _ in dets]
    assert np.asarray(cls)[keep].tolist() == [k for _, _, k in dets]
    np.testing.assert_array_equal(np.asarray(score)[keep], [-v for v, _, _ in dets])


def test_plus_one_default_is_off():
    # The default stays the no-"+1" IoU: the hand-worked pair at 0.49 keeps both boxes.
    b = jnp.asarray([[0, 0, 9, 9], [0, 0, 9, 19]], jnp.float32)
    _, keep = nms(b, jnp.asarray([0.9, 0.8]), 0.49, 2)
    assert int(np.sum(np.asarray(keep))) == 2
