import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.ops import anchors


def _py_faster_rcnn_anchors(base_size=16, ratios=(0.33, 0.5, 1, 2, 3), scales=(8, 16, 32)):
    """Direct transcription of py-faster-rcnn's generate_anchors (inclusive, +1 sizes)."""
    out = []
    w = h = base_size
    x_ctr = y_ctr = 0.5 * (base_size - 1)
    for r in ratios:
        ws = np.round(np.sqrt(w * h / r))
        hs = np.round(ws * r)
        for s in scales:
            ww, hh = ws * s, hs * s
            out.append([x_ctr - 0.5 * (ww - 1), y_ctr - 0.5 * (hh - 1),
                        x_ctr + 0.5 * (ww - 1), y_ctr + 0.5 * (hh - 1)])
    return np.array(out)


def test_rpn_anchor_shape_and_sizes():
    a = anchors.rpn_anchors(3, 5)
    assert a.shape == (3 * 5 * 15, 4) and a.dtype == np.float32
    base = anchors.base_anchors()
    w = base[:, 2] - base[:, 0]
    h = base[:, 3] - base[:, 1]
    ratios = np.repeat([0.33, 0.5, 1, 2, 3], 3)
    scales = np.tile([8, 16, 32], 5)
    np.testing.assert_allclose(w * h, (16.0 * scales) ** 2, rtol=1e-5)
    np.testing.assert_allclose(h / w, ratios, rtol=1e-5)
    np.testing.assert_allclose(w, 16 * scales * np.sqrt(1 / ratios), rtol=1e-5)


def test_rpn_anchor_order_matches_head_reshape():
    fh, fw, stride = 4, 6, 16
    a = anchors.rpn_anchors(fh, fw, stride=stride)
    grid = a.reshape(fh, fw, 15, 4)  # what (B, h, w, A*4) -> (B, h*w*A, 4) implies
    base = anchors.base_anchors()
    for y in range(fh):
        for x in range(fw):
            for k in range(15):
                cx = 0.5 * (grid[y, x, k, 0] + grid[y, x, k, 2])
                cy = 0.5 * (grid[y, x, k, 1] + grid[y, x, k, 3])
                assert cx == pytest.approx((x + 0.5) * stride)
                assert cy == pytest.approx((y + 0.5) * stride)
                np.testing.assert_allclose(grid[y, x, k] - [cx, cy, cx, cy], base[k], atol=1e-4)
    # the head output's flat index (y * fw + x) * A + a addresses the same anchor
    head = np.arange(fh * fw * 15 * 4).reshape(1, fh, fw, 15 * 4)
    flat = head.reshape(1, fh * fw * 15, 4)
    assert flat[0, (2 * fw + 3) * 15 + 7, 0] == head[0, 2, 3, 7 * 4]


def test_rpn_anchors_close_to_py_faster_rcnn():
    ref = _py_faster_rcnn_anchors()
    ours = anchors.base_anchors() + 7.5  # py-faster-rcnn centres cell 0 at (base - 1) / 2
    ref_w = ref[:, 2] - ref[:, 0] + 1
    ref_h = ref[:, 3] - ref[:, 1] + 1
    w = ours[:, 2] - ours[:, 0]
    h = ours[:, 3] - ours[:, 1]
    # same ratio-major order, sizes equal up to py-faster-rcnn's integer rounding of the
    # base-size anchor (largest for ratio 0.5: h = round(11.5) = 12 instead of 11.3)
    np.testing.assert_allclose(w, ref_w, rtol=0.07)
    np.testing.assert_allclose(h, ref_h, rtol=0.07)
    np.testing.assert_allclose(0.5 * (ours[:, 0] + ours[:, 2]), 0.5 * (ref[:, 0] + ref[:, 2]))


def test_default_grasp_angles():
    np.testing.assert_allclose(anchors.default_grasp_angles(4), [-67.5, -22.5, 22.5, 67.5])
    np.testing.assert_allclose(anchors.default_grasp_angles(6), [-75, -45, -15, 15, 45, 75])


def test_grasp_anchors_layout():
    roi = np.array([10.0, 20.0, 80.0, 55.0], np.float32)  # cells 10 x 5 px
    g = anchors.grasp_anchors(roi, grid=7, k=4, size=12.0)
    assert g.shape == (7 * 7 * 4, 5)
    ang = [-67.5, -22.5, 22.5, 67.5]
    for iy in range(7):
        for ix in range(7):
            for a in range(4):
                np.testing.assert_allclose(
                    g[(iy * 7 + ix) * 4 + a],
                    [10 + (ix + 0.5) * 10, 20 + (iy + 0.5) * 5, 12, 12, ang[a]], atol=1e-5)
    # head output (R, grid, grid, k*5) reshaped to (R, grid*grid*k, 5) lines up
    head = np.arange(7 * 7 * 4 * 5).reshape(1, 7, 7, 20)
    assert head.reshape(1, -1, 5)[0, (3 * 7 + 5) * 4 + 2, 0] == head[0, 3, 5, 10]


def test_grasp_anchors_batched_jnp_matches_numpy():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (2, 3, 2))
    rois = np.concatenate([xy, xy + rng.uniform(5, 50, (2, 3, 2))], -1).astype(np.float32)
    ref = anchors.grasp_anchors(rois, grid=5, k=3, size=24.0, angles=[-60, 0, 60])
    assert ref.shape == (2, 3, 75, 5)
    fn = jax.jit(lambda r: anchors.grasp_anchors(r, 5, 3, 24.0, (-60, 0, 60), xp=jnp))
    np.testing.assert_allclose(np.asarray(fn(jnp.asarray(rois))), ref, rtol=1e-5, atol=1e-4)
    for b in range(2):
        for r in range(3):
            np.testing.assert_allclose(ref[b, r], anchors.grasp_anchors(
                rois[b, r], 5, 3, 24.0, [-60, 0, 60]))
