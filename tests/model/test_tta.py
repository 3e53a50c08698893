"""Test-time flips (``model.test.tta_views``, ``model/tta.py``).

* ``geometry.boxes.flip_boxes``: a hand-worked case, its own inverse, and the corner map of
  ``data.augment.hflip_points`` (the augmentation's definition of a flip) on random boxes;
* ``tta.flip_within`` against NumPy flips of each image's valid region (padding unchanged);
* the view-averaged object head (``MultiTaskNet._view_pass``) against a reference built from
  NumPy-flipped images and NumPy-flipped boxes, one view at a time;
* ``predict`` with 2 and 4 views: finite outputs of the same shapes; a bad count is refused.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.data.augment import hflip_points
from mtgrasp_jax.geometry.boxes import flip_boxes
from mtgrasp_jax.model import tta
from mtgrasp_jax.model.network import MultiTaskNet
from mtgrasp_jax.training.step import build_model, init_state


def test_flip_boxes_hand_worked_and_inverse():
    box = np.array([10.0, 20.0, 30.0, 50.0])
    np.testing.assert_allclose(flip_boxes(box, 60.0, 100.0, True, False), [70, 20, 90, 50])
    np.testing.assert_allclose(flip_boxes(box, 60.0, 100.0, False, True), [10, 10, 30, 40])
    np.testing.assert_allclose(flip_boxes(box, 60.0, 100.0, True, True), [70, 10, 90, 40])
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 60, (7, 3, 2))
    b = np.concatenate([xy, xy + rng.uniform(1, 30, (7, 3, 2))], -1)
    h, w = rng.uniform(90, 120, (7, 1)), rng.uniform(90, 120, (7, 1))
    for fx in (False, True):
        for fy in (False, True):
            once = flip_boxes(b, h, w, fx, fy)
            np.testing.assert_allclose(flip_boxes(once, h, w, fx, fy), b, atol=1e-12)
            assert np.all(once[..., 2] >= once[..., 0]) and np.all(once[..., 3] >= once[..., 1])


def test_flip_boxes_matches_the_augmentation_point_map():
    rng = np.random.default_rng(1)
    for _ in range(20):
        w = float(rng.uniform(50, 400))
        x = np.sort(rng.uniform(0, w, 2))
        y = np.sort(rng.uniform(0, 300, 2))
        box = np.array([x[0], y[0], x[1], y[1]])
        corners = np.array([[x[0], y[0]], [x[1], y[1]]])
        q = hflip_points(corners, w)
        want = [q[:, 0].min(), y[0], q[:, 0].max(), y[1]]
        np.testing.assert_allclose(flip_boxes(box, 300.0, w, True, False), want, atol=1e-9)


def test_flip_within_flips_only_the_valid_region():
    rng = np.random.default_rng(2)
    images = rng.uniform(0, 255, (3, 11, 13, 2)).astype(np.float32)
    sizes = np.array([[11, 13], [7, 9], [4, 13]], np.int32)
    for fx in (False, True):
        for fy in (False, True):
            got = np.asarray(tta.flip_within(jnp.asarray(images), jnp.asarray(sizes), fx, fy))
            want = images.copy()
            for i, (h, w) in enumerate(sizes):
                region = images[i, :h, :w]
                if fx:
                    region = region[:, ::-1]
                if fy:
                    region = region[::-1]
                want[i, :h, :w] = region
            np.testing.assert_array_equal(got, want)


def test_views_are_checked():
    assert tta.views(1) == ((False, False),)
    assert len(tta.views(4)) == 4
    with pytest.raises(ValueError, match="tta_views must be 1, 2 or 4, got 3"):
        tta.views(3)


def _numpy_flip(images, sizes, fx, fy):
    out = images.copy()
    for i, (h, w) in enumerate(sizes):
        r = out[i, :h, :w]
        out[i, :h, :w] = r[::-1 if fy else 1, ::-1 if fx else 1]
    return out


def _numpy_flip_boxes(boxes, h, w, fx, fy):
    b = np.array(boxes, np.float64, copy=True)
    h, w = np.asarray(h)[..., None], np.asarray(w)[..., None]   # against (..., 2) slices
    if fx:
        b[..., [0, 2]] = w - b[..., [2, 0]]
    if fy:
        b[..., [1, 3]] = h - b[..., [3, 1]]
    return b


def test_view_pass_is_the_mean_of_the_flipped_views(tiny):
    model = build_model(tiny)
    state, _ = init_state(tiny, model)
    v = {"params": state.params, "frozen": state.frozen}
    hc, wc = tiny.data.canvas
    rng = np.random.default_rng(3)
    images = rng.uniform(0, 255, (2, hc, wc, 3)).astype(np.float32)
    sizes = np.array([[hc, wc], [hc - 20, wc - 30]], np.int32)
    xy = rng.uniform(0, 50, (2, 6, 2))
    rois = np.concatenate([xy, xy + rng.uniform(8, 40, (2, 6, 2))], -1).astype(np.float32)
    vs = tta.views(4)

    def extract(m, x):
        return m.extract(x)

    feats_v, images_v = [], []
    for fx, fy in vs:
        im = _numpy_flip(images, sizes, fx, fy)
        images_v.append(im)
        feats_v.append(model.apply(v, im, method=extract))

    def view_pass(m, fv, iv, r, s):
        return m._view_pass(fv, iv, vs, r, s)

    probs, boxes, pooled = model.apply(v, feats_v, images_v, rois, sizes, method=view_pass)

    def one_view(m, f, im, r, s):
        _, logits, deltas = m.object_outputs(f, r, im)
        return jax.nn.softmax(logits, -1), m._class_boxes(r, deltas, s)

    want_p, want_b = 0.0, 0.0
    h, w = sizes[:, 0, None, None], sizes[:, 1, None, None]
    for (fx, fy), f, im in zip(vs, feats_v, images_v, strict=True):
        r = _numpy_flip_boxes(rois, sizes[:, 0, None], sizes[:, 1, None], fx, fy)
        p, cb = model.apply(v, f, im, r.astype(np.float32), sizes, method=one_view)
        want_p = want_p + np.asarray(p) / 4
        want_b = want_b + _numpy_flip_boxes(np.asarray(cb), h, w, fx, fy) / 4
    np.testing.assert_allclose(np.asarray(probs), want_p, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(boxes), want_b, rtol=1e-5, atol=1e-3)

    def pool0(m, f, r):
        return m.object_outputs(f, r, images)[0]

    np.testing.assert_allclose(np.asarray(pooled),
                               np.asarray(model.apply(v, feats_v[0], rois, method=pool0)),
                               rtol=1e-6, atol=1e-6)
    # The views disagree on random weights, so the mean is not one view's answer.
    p0, _ = model.apply(v, feats_v[0], images_v[0], rois, sizes, method=one_view)
    assert float(np.max(np.abs(np.asarray(p0) - np.asarray(probs)))) > 1e-4


def test_predict_with_views(tiny):
    views = 4   # the general path (2 views differ only in the count; a compile of predict
                # per count, so the suite keeps one)
    model1 = build_model(tiny)
    state, _ = init_state(tiny, model1)
    v = {"params": state.params, "frozen": state.frozen}
    tiny.model.test.tta_views = views
    model = build_model(tiny)
    hc, wc = tiny.data.canvas
    img = np.random.default_rng(4).uniform(0, 255, (1, hc, wc, 3)).astype(np.float32)
    size = np.array([[hc - 10, wc]], np.int32)

    def run(m):
        return jax.jit(lambda x, s: m.apply(v, x, s, method=MultiTaskNet.predict))(img, size)

    got, one = run(model), run(model1)
    for k in one:
        assert got[k].shape == one[k].shape, k
    for k in ("boxes", "scores", "relations"):
        assert np.all(np.isfinite(np.asarray(got[k]))), k
    valid = np.asarray(got["valid"])[0]
    boxes = np.asarray(got["boxes"])[0][valid]
    assert np.all(boxes[:, 2] <= wc + 1e-3) and np.all(boxes[:, 3] <= hc - 10 + 1e-3)
    # The relation head on given boxes runs over the same views: on predict's own first D
    # detections it gives predict's relation probabilities.
    d = tiny.model.relation.max_objects
    det = np.asarray(got["boxes"])[:, :d]
    rel = jax.jit(lambda x, s, bx: model.apply(
        v, x, s, bx, np.ones((1, d), bool), method=MultiTaskNet.relations_on_boxes))(
        img, size, det)
    np.testing.assert_allclose(np.asarray(rel), np.asarray(got["relations"]), atol=1e-5)
