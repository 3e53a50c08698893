"""Boxes: IoU, delta encode/decode and clipping against direct NumPy transcriptions."""

import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.geometry import boxes


def _random_boxes(rng, n, size=100.0):
    xy = rng.uniform(0, size, (n, 2))
    wh = rng.uniform(1, size / 2, (n, 2))
    return np.concatenate([xy, xy + wh], axis=1)


def _iou_loop(a, b):
    out = np.zeros((len(a), len(b)))
    for i, p in enumerate(a):
        for j, q in enumerate(b):
            iw = max(0.0, min(p[2], q[2]) - max(p[0], q[0]))
            ih = max(0.0, min(p[3], q[3]) - max(p[1], q[1]))
            inter = iw * ih
            union = (p[2] - p[0]) * (p[3] - p[1]) + (q[2] - q[0]) * (q[3] - q[1]) - inter
            out[i, j] = inter / union
    return out


def test_pairwise_iou_matches_loop_numpy_and_jax():
    rng = np.random.default_rng(0)
    a, b = _random_boxes(rng, 17), _random_boxes(rng, 11)
    want = _iou_loop(a, b)
    np.testing.assert_allclose(boxes.pairwise_iou(a, b), want, rtol=1e-12)
    got = jax.jit(lambda x, y: boxes.pairwise_iou(x, y, xp=jnp))(a.astype(np.float32),
                                                                  b.astype(np.float32))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-6)


def test_pairwise_iou_masks_padding_and_batches():
    rng = np.random.default_rng(1)
    a, b = _random_boxes(rng, 2 * 5).reshape(2, 5, 4), _random_boxes(rng, 2 * 4).reshape(2, 4, 4)
    va = rng.random((2, 5)) > 0.3
    vb = rng.random((2, 4)) > 0.3
    got = boxes.pairwise_iou(a, b, va, vb)
    for n in range(2):
        want = _iou_loop(a[n], b[n]) * va[n][:, None] * vb[n][None, :]
        np.testing.assert_allclose(got[n], want, rtol=1e-12)
    # Degenerate (zero-area) pairs give 0, not NaN.
    z = np.zeros((1, 4))
    assert boxes.pairwise_iou(z, z)[0, 0] == 0.0


def test_encode_decode_round_trip_and_formula():
    rng = np.random.default_rng(2)
    a, g = _random_boxes(rng, 50), _random_boxes(rng, 50)
    stds = (0.1, 0.1, 0.2, 0.2)
    d = boxes.encode(g, a, stds)
    # Direct transcription of the Faster R-CNN formula.
    aw, ah = a[:, 2] - a[:, 0], a[:, 3] - a[:, 1]
    gw, gh = g[:, 2] - g[:, 0], g[:, 3] - g[:, 1]
    want = np.stack([(g[:, 0] + gw / 2 - a[:, 0] - aw / 2) / aw / 0.1,
                     (g[:, 1] + gh / 2 - a[:, 1] - ah / 2) / ah / 0.1,
                     np.log(gw / aw) / 0.2, np.log(gh / ah) / 0.2], 1)
    np.testing.assert_allclose(d, want, rtol=1e-10)
    np.testing.assert_allclose(boxes.decode(d, a, stds), g, rtol=1e-9, atol=1e-9)
    dj = jax.jit(lambda d, a: boxes.decode(d, a, stds, xp=jnp))(d.astype(np.float32),
                                                                a.astype(np.float32))
    np.testing.assert_allclose(np.asarray(dj), g, rtol=1e-4, atol=1e-3)


def test_decode_clamps_log_size():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    out = boxes.decode(np.array([[0.0, 0.0, 100.0, 100.0]]), a)
    w = out[0, 2] - out[0, 0]
    np.testing.assert_allclose(w, 10.0 * np.exp(boxes.BBOX_XFORM_CLIP), rtol=1e-9)


def test_clip_to_image_per_batch_size():
    b = np.array([[[-5.0, -3.0, 50.0, 70.0]], [[10.0, 20.0, 500.0, 600.0]]])
    out = boxes.clip_to_image(b, np.array([[40.0], [300.0]]), np.array([[45.0], [400.0]]))
    np.testing.assert_array_equal(out, [[[0, 0, 45, 40]], [[10, 20, 400, 300]]])
