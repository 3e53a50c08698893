"""Augmentation, resizing and padding: every label transformed exactly."""

import numpy as np
import pytest

from mtgrasp_jax.data import augment as A
from mtgrasp_jax.geometry.grasps import angle_difference, corners_to_rect, rect_to_corners
from mtgrasp_jax.labels import NONE, PARENT

H, W = 48, 64


def _random_grasps(rng, n=50):
    return np.stack([rng.uniform(5, W - 5, n), rng.uniform(5, H - 5, n), rng.uniform(2, 30, n),
                     rng.uniform(2, 15, n), rng.uniform(-89.9, 90, n)], axis=1).astype(np.float32)


def _random_boxes(rng, n=20):
    xy = rng.uniform(0, [W - 10, H - 10], (n, 2))
    wh = rng.uniform(1, 10, (n, 2))
    return np.concatenate([xy, xy + wh], axis=1).astype(np.float32)


def _same_rectangles(g_out, corners_expected):
    """Compare grasps as sets of corners and as 5-tuples (theta mod 180)."""
    got = rect_to_corners(g_out.astype(np.float64))
    for a, b in zip(got, corners_expected, strict=True):
        d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
        assert d.min(axis=1).max() < 1e-3 and d.min(axis=0).max() < 1e-3
    ref = corners_to_rect(corners_expected)
    np.testing.assert_allclose(g_out[:, :4], ref[:, :4], atol=1e-3)
    assert np.abs(angle_difference(g_out[:, 4], ref[:, 4])).max() < 1e-3


def _point_map_flip(p):
    q = p.copy()
    q[..., 0] = W - p[..., 0]
    return q


def _point_map_rot90_ccw(p, h, w):
    # np.rot90 (k=1): out[i, j] = in[j, w - 1 - i] -> continuous (x, y) -> (y, w - x)
    return np.stack([p[..., 1], w - p[..., 0]], axis=-1)


def test_hflip_labels_and_pixels():
    rng = np.random.default_rng(0)
    g, b = _random_grasps(rng), _random_boxes(rng)
    img = np.zeros((H, W, 3), np.uint8)
    img[7, 11] = (255, 0, 0)
    out, b2, g2 = A.hflip(img, b, g)
    assert out.shape == img.shape
    ys, xs = np.nonzero(out[..., 0])
    assert (xs[0], ys[0]) == (W - 1 - 11, 7)
    # The pixel's continuous square maps onto the new pixel's square.
    px = np.array([[[11, 7], [12, 8]]], np.float32).reshape(1, 4)
    np.testing.assert_allclose(A.hflip(img, px, np.zeros((0, 5)))[1], [[xs[0], 7, xs[0] + 1, 8]])
    np.testing.assert_allclose(b2, np.stack([W - b[:, 2], b[:, 1], W - b[:, 0], b[:, 3]], 1),
                               atol=1e-4)
    _same_rectangles(g2, _point_map_flip(rect_to_corners(g.astype(np.float64))))
    # Closed form: theta -> -theta, cx -> W - cx.
    np.testing.assert_allclose(g2[:, 0], W - g[:, 0], atol=1e-4)
    assert np.abs(angle_difference(g2[:, 4], -g[:, 4])).max() < 1e-3


@pytest.mark.parametrize("k", [1, 2, 3])
def test_rot90_labels_and_pixels(k):
    rng = np.random.default_rng(k)
    g, b = _random_grasps(rng), _random_boxes(rng)
    img = np.zeros((H, W, 3), np.uint8)
    img[5, 40] = (0, 255, 0)
    out, b2, g2 = A.rot90(img, b, g, k)
    assert out.shape == ((W, H, 3) if k % 2 else (H, W, 3))
    ys, xs = np.nonzero(out[..., 1])
    # Independent point map, applied k times.
    def pmap(p):
        h, w = H, W
        for _ in range(k):
            p = _point_map_rot90_ccw(p, h, w)
            h, w = w, h
        return p
    centre = pmap(np.array([40.5, 5.5]))
    np.testing.assert_allclose(centre, [xs[0] + 0.5, ys[0] + 0.5])
    c = pmap(rect_to_corners(g.astype(np.float64)))
    _same_rectangles(g2, c)
    # Closed form: turning the picture 90 degrees counter-clockwise on screen (y down)
    # subtracts 90 degrees from theta.
    assert np.abs(angle_difference(g2[:, 4], g[:, 4] - 90.0 * k)).max() < 1e-3
    bc = pmap(np.stack([b[:, [0, 1]], b[:, [2, 1]], b[:, [2, 3]], b[:, [0, 3]]], 1).astype(float))
    np.testing.assert_allclose(b2, np.concatenate([bc.min(1), bc.max(1)], 1), atol=1e-4)
    # Boxes keep their size (swapped for odd k).
    bw, bh = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    np.testing.assert_allclose(b2[:, 2] - b2[:, 0], bh if k % 2 else bw, atol=1e-4)


def test_rot90_four_times_is_identity():
    rng = np.random.default_rng(5)
    g, b = _random_grasps(rng), _random_boxes(rng)
    img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    out, b2, g2 = img, b, g
    for _ in range(4):
        out, b2, g2 = A.rot90(out, b2, g2, 1)
    np.testing.assert_array_equal(out, img)
    np.testing.assert_allclose(b2, b, atol=1e-3)
    _same_rectangles(g2, rect_to_corners(g.astype(np.float64)))


def test_photometric_is_seeded_and_in_range():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    outs = [A.photometric(img, np.random.default_rng(3)) for _ in range(2)]
    np.testing.assert_array_equal(outs[0], outs[1])
    for s in range(20):
        o = A.photometric(img, np.random.default_rng(s))
        assert o.shape == img.shape and o.dtype == np.float32
        assert o.min() >= 0 and o.max() <= 255
    assert not np.array_equal(A.photometric(img, np.random.default_rng(1)),
                              A.photometric(img, np.random.default_rng(2)))


def test_random_augment_composes_exactly():
    """The composed augmentation equals the explicit flip/rot90 chosen by the same RNG."""
    rng = np.random.default_rng(11)
    g, b = _random_grasps(rng), _random_boxes(rng)
    img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    for seed in range(8):
        out, b2, g2 = A.random_augment(img, b, g, np.random.default_rng(seed), photo=False)
        r = np.random.default_rng(seed)
        e_img, e_b, e_g = img, b, g
        if r.uniform() < 0.5:
            e_img, e_b, e_g = A.hflip(e_img, e_b, e_g)
        k = int(r.integers(4))
        e_img, e_b, e_g = A.rot90(e_img, e_b, e_g, k)
        np.testing.assert_array_equal(out, e_img)
        np.testing.assert_allclose(b2, e_b)
        np.testing.assert_allclose(g2, e_g)


def test_resize_scale_rule_and_rotated_vmrd_fits():
    # VMRD 756 x 1008 at the paper setting: short side 600.
    assert A.resize_scale(756, 1008, 600, 1000, (608, 800)) == pytest.approx(
        min(600 / 756, 800 / 1008))
    # Turned by 90 degrees: capped by the canvas height.
    s = A.resize_scale(1008, 756, 600, 1000, (608, 800))
    assert s == pytest.approx(608 / 1008)
    assert round(1008 * s) <= 608 and round(756 * s) <= 800
    # max_size caps a long image.
    assert A.resize_scale(100, 1000, 600, 1000, (2000, 2000)) == pytest.approx(1.0)


def test_resize_and_pad_places_top_left_and_scales_labels():
    rng = np.random.default_rng(0)
    img = rng.integers(1, 255, (H, W, 3), dtype=np.uint8)
    g, b = _random_grasps(rng), _random_boxes(rng)
    out, b2, g2, scale, (rh, rw) = A.resize_and_pad(img, b, g, 96, 200, (112, 160))
    assert scale == pytest.approx(2.0)
    assert (rh, rw) == (96, 128) and out.shape == (112, 160, 3) and out.dtype == np.float32
    assert out[:rh, :rw].min() > 0 and out[rh:].max() == 0 and out[:, rw:].max() == 0
    np.testing.assert_allclose(b2, b * 2, atol=1e-4)
    np.testing.assert_allclose(g2[:, :4], g[:, :4] * 2, atol=1e-4)
    np.testing.assert_allclose(g2[:, 4], g[:, 4])


def test_to_fixed_shapes_layout_and_truncation():
    boxes = np.array([[0, 0, 10, 10], [5, 5, 20, 20], [1, 1, 3, 3]], np.float32)
    classes = np.array([3, 1, 2], np.int32)
    rel = np.array([[NONE, PARENT, NONE], [1, NONE, NONE], [NONE, NONE, NONE]], np.int32)
    grasps = np.arange(12 * 5, dtype=np.float32).reshape(12, 5)
    owner = np.array([0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 2], np.int32)
    img = np.zeros((16, 24, 3), np.float32)
    labels = A.ExampleLabels(boxes, classes, rel, grasps, owner)
    ex = A.to_fixed_shapes(img, (10, 20), 0.5, labels, 7, max_objects=2, max_grasps=5,
                           rng=np.random.default_rng(0))
    expect = {"image": ((16, 24, 3), np.float32), "image_size": ((2,), np.int32),
              "scale": ((), np.float32), "boxes": ((2, 4), np.float32),
              "classes": ((2,), np.int32), "object_valid": ((2,), np.bool_),
              "relations": ((2, 2), np.int32), "grasps": ((5, 5), np.float32),
              "grasp_owner": ((5,), np.int32), "grasp_valid": ((5,), np.bool_),
              "index": ((), np.int32)}
    assert set(ex) == set(expect)
    for k, (shape, dtype) in expect.items():
        assert np.shape(ex[k]) == shape and np.asarray(ex[k]).dtype == dtype, k
    np.testing.assert_array_equal(ex["boxes"], boxes[:2])
    np.testing.assert_array_equal(ex["relations"], rel[:2, :2])
    assert ex["object_valid"].all() and ex["grasp_valid"].all()
    assert set(ex["grasp_owner"]) <= {0, 1}  # grasps of the dropped object are gone
    # Chosen grasps are rows of the original with owner < 2, in order.
    rows = [int(r[0]) // 5 for r in ex["grasps"]]
    assert rows == sorted(rows) and all(owner[r] < 2 for r in rows)
    # Padding.
    ex = A.to_fixed_shapes(img, (10, 20), 0.5, labels._replace(grasps=grasps[:2],
                                                                grasp_owner=owner[:2]), 0,
                           max_objects=4, max_grasps=6)
    np.testing.assert_array_equal(ex["object_valid"], [1, 1, 1, 0])
    np.testing.assert_array_equal(ex["grasp_valid"], [1, 1, 0, 0, 0, 0])
    assert (ex["relations"][3] == NONE).all() and ex["classes"][3] == 0
