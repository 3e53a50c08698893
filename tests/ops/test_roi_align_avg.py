"""RoIAlignAvg (``ops/roi_align_avg.py``) against a loop transcription of the authors' kernel
(longcw's RoIAlign at 8 x 8, one bilinear sample per point, zero outside the map, extrapolation
in its last row and column; then a 2 x 2 mean), on random boxes and hand-worked cases."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.ops.roi_align_avg import roi_align_avg_per_image


def _kernel_reference(f, box, n, scale):
    """f (H, W, C) float64; box (4,) -> (n, n, C), the kernel's loops written out."""
    hgt, wid = f.shape[:2]
    x1, y1, x2, y2 = (float(v) for v in box)
    start_w, start_h = x1 * scale, y1 * scale
    roi_w = max(x2 * scale - start_w + 1.0, 0.0)
    roi_h = max(y2 * scale - start_h + 1.0, 0.0)
    grid = np.zeros((n + 1, n + 1, f.shape[2]))
    for ph in range(n + 1):
        for pw in range(n + 1):
            h = start_h + ph * roi_h / n
            w = start_w + pw * roi_w / n
            if h < 0 or h >= hgt or w < 0 or w >= wid:
                continue
            hs, ws = min(math.floor(h), hgt - 2), min(math.floor(w), wid - 2)
            hr, wr = h - hs, w - ws
            grid[ph, pw] = ((1 - hr) * (1 - wr) * f[hs, ws] + (1 - hr) * wr * f[hs, ws + 1]
                            + hr * (1 - wr) * f[hs + 1, ws] + hr * wr * f[hs + 1, ws + 1])
    return 0.25 * (grid[:-1, :-1] + grid[:-1, 1:] + grid[1:, :-1] + grid[1:, 1:])


def test_matches_the_kernel_on_random_boxes():
    rng = np.random.default_rng(0)
    b, hgt, wid, c, n = 2, 9, 12, 3, 7
    f = rng.normal(size=(b, hgt, wid, c)).astype(np.float32)
    xy = rng.uniform(-40, 200, (b, 6, 2))
    wh = rng.uniform(4, 120, (b, 6, 2))
    boxes = np.concatenate([xy, xy + wh], -1).astype(np.float32)
    boxes[0, 0] = [0, 0, 191, 143]          # the whole map: samples in the last row/column
    boxes[1, 1] = [150, 100, 190, 140]      # bottom-right corner, extrapolated
    got = np.asarray(jax.jit(lambda f, b: roi_align_avg_per_image(f, b, n, 1 / 16))(f, boxes))
    assert got.shape == (b, 6, n, n, c)
    for i in range(b):
        for r in range(6):
            want = _kernel_reference(f[i].astype(np.float64), boxes[i, r], n, 1 / 16)
            np.testing.assert_allclose(got[i, r], want, rtol=1e-5, atol=1e-5)


def test_hand_worked_on_a_linear_map():
    # f(y, x) = 10 y + x on a 3 x 3 map at scale 1, one output bin (the mean of 4 corners):
    # box [0, 0, 1, 1]: size 1 - 0 + 1 = 2, corners at 0 and 2: (0 + 2 + 20 + 22) / 4 = 11;
    # box [0, 0, 1.5, 1.5]: corners at 0 and 2.5, extrapolated (linear f: exact):
    #   (0 + 2.5 + 25 + 27.5) / 4 = 13.75;
    # box [0, 0, 2, 2]: corners at 0 and 3 = H: those three samples are 0: (0 + 0 + 0 + 0) / 4.
    # box [1, 0, 1, 0]: corners at x = 1 and 2, y = 0 and 1: (1 + 2 + 11 + 12) / 4 = 6.5.
    y, x = np.mgrid[0:3, 0:3]
    f = (10.0 * y + x)[None, :, :, None].astype(np.float32)
    boxes = np.array([[[0, 0, 1, 1], [0, 0, 1.5, 1.5], [0, 0, 2, 2], [1, 0, 1, 0]]], np.float32)
    got = np.asarray(roi_align_avg_per_image(jnp.asarray(f), jnp.asarray(boxes), 1, 1.0))
    np.testing.assert_allclose(got[0, :, 0, 0, 0], [11.0, 13.75, 0.0, 6.5], rtol=1e-6)


def test_gradient_reaches_the_features_only():
    rng = np.random.default_rng(1)
    f = jnp.asarray(rng.normal(size=(1, 6, 6, 2)), jnp.float32)
    boxes = jnp.array([[[8.0, 8.0, 60.0, 40.0]]])
    gf, gb = jax.grad(lambda f, b: jnp.sum(roi_align_avg_per_image(f, b, 3, 1 / 16) ** 2),
                      argnums=(0, 1))(f, boxes)
    assert float(jnp.abs(gf).sum()) > 0 and float(jnp.abs(gb).sum()) == 0.0
