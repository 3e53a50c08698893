"""Caffe RoIPool (``ops/roi_pool.py``) against loop transcriptions of the authors' CUDA kernels
(``roi_pooling_kernel.cu``: ROIPoolForward and ROIPoolBackward, float32 arithmetic, C ``round``),
on random boxes and hand-worked cases."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.ops.roi_pool import (
    float32_bin_edges,
    roi_pool_bins,
    roi_pool_per_image,
    round_half_away_from_zero,
)

FLT_MAX = float(np.finfo(np.float32).max)


def _c_round(v):
    """C ``round`` of a float32 value (exact in double: floor(|v| + 0.5), sign back)."""
    return int(math.copysign(math.floor(abs(v) + 0.5), v))


def _corners(box, scale):
    sc = np.float32(scale)
    return [_c_round(float(np.float32(v) * sc)) for v in box]   # start_w, start_h, end_w, end_h


def _kernel_forward(f, boxes, n, scale):
    """ROIPoolForward written out. f (H, W, C) float32, boxes (R, 4) -> out (R, n, n, C) float32,
    argmax (R, n, n, C) int (h * W + w, -1 for an empty bin)."""
    hgt, wid, ch = f.shape
    out = np.zeros((len(boxes), n, n, ch), np.float32)
    arg = np.full((len(boxes), n, n, ch), -1)
    for r, box in enumerate(boxes):
        sw, sh, ew, eh = _corners(box, scale)
        roi_w, roi_h = max(ew - sw + 1, 1), max(eh - sh + 1, 1)
        bin_h = np.float32(roi_h) / np.float32(n)
        bin_w = np.float32(roi_w) / np.float32(n)
        for ph in range(n):
            for pw in range(n):
                hs = int(np.floor(np.float32(ph) * bin_h))
                ws = int(np.floor(np.float32(pw) * bin_w))
                he = int(np.ceil(np.float32(ph + 1) * bin_h))
                we = int(np.ceil(np.float32(pw + 1) * bin_w))
                hs, he = min(max(hs + sh, 0), hgt), min(max(he + sh, 0), hgt)
                ws, we = min(max(ws + sw, 0), wid), min(max(we + sw, 0), wid)
                empty = he <= hs or we <= ws
                for c in range(ch):
                    maxval, maxidx = (0.0 if empty else -FLT_MAX), -1
                    for h in range(hs, he):
                        for w in range(ws, we):
                            if f[h, w, c] > maxval:
                                maxval, maxidx = f[h, w, c], h * wid + w
                    out[r, ph, pw, c], arg[r, ph, pw, c] = maxval, maxidx
    return out, arg


def _kernel_backward(top_diff, arg, boxes, hgt, wid, n, scale):
    """ROIPoolBackward written out: for every bottom cell, the sum over the boxes that contain it
    ([start, end] inclusive) and over its float32 "feasible" bins whose arg-max is this cell."""
    ch = top_diff.shape[-1]
    grad = np.zeros((hgt, wid, ch), np.float64)
    for r, box in enumerate(boxes):
        sw, sh, ew, eh = _corners(box, scale)
        roi_w, roi_h = max(ew - sw + 1, 1), max(eh - sh + 1, 1)
        bin_h = np.float32(roi_h) / np.float32(n)
        bin_w = np.float32(roi_w) / np.float32(n)
        for h in range(hgt):
            for w in range(wid):
                if not (sw <= w <= ew and sh <= h <= eh):
                    continue
                phs = int(np.floor(np.float32(h - sh) / bin_h))
                phe = int(np.ceil(np.float32(h - sh + 1) / bin_h))
                pws = int(np.floor(np.float32(w - sw) / bin_w))
                pwe = int(np.ceil(np.float32(w - sw + 1) / bin_w))
                phs, phe = min(max(phs, 0), n), min(max(phe, 0), n)
                pws, pwe = min(max(pws, 0), n), min(max(pwe, 0), n)
                for c in range(ch):
                    for ph in range(phs, phe):
                        for pw in range(pws, pwe):
                            if arg[r, ph, pw, c] == h * wid + w:
                                grad[h, w, c] += top_diff[r, ph, pw, c]
    return grad


_pool = jax.jit(roi_pool_per_image, static_argnames=("output_size", "spatial_scale",
                                                      "channel_block"))


def _check_against_kernel(f, boxes, n, scale, channel_block=None, seed=0):
    got = np.asarray(_pool(f, boxes, output_size=n, spatial_scale=scale,
                           channel_block=channel_block))
    g = np.random.default_rng(seed).normal(size=got.shape).astype(np.float32)
    grad = jax.jit(jax.grad(lambda x: jnp.sum(roi_pool_per_image(
        x, boxes, n, scale, channel_block) * g)))(f)
    for i in range(f.shape[0]):
        want, arg = _kernel_forward(f[i], boxes[i], n, scale)
        np.testing.assert_array_equal(got[i], want)
        want_grad = _kernel_backward(g[i], arg, boxes[i], f.shape[1], f.shape[2], n, scale)
        np.testing.assert_allclose(np.asarray(grad[i]), want_grad, rtol=1e-6, atol=1e-6)


def _random_boxes(rng, b, r, lo, hi, min_wh, max_wh):
    xy = rng.uniform(lo, hi, (b, r, 2))
    wh = rng.uniform(min_wh, max_wh, (b, r, 2))
    return np.concatenate([xy, xy + wh], -1).astype(np.float32)


@pytest.mark.parametrize("n", [7, 5])
def test_matches_the_kernel_on_random_boxes(n):
    rng = np.random.default_rng(n)
    b, hgt, wid, c = 2, 9, 12, 3
    f = rng.normal(size=(b, hgt, wid, c)).astype(np.float32)
    boxes = _random_boxes(rng, b, 8, -60, 200, 1, 150)
    boxes[0, 0] = [0, 0, 191, 143]          # the whole map
    boxes[0, 1] = [100, 50, 40, 20]         # inverted (malformed): one cell, no gradient
    boxes[1, 0] = [-300, -300, 500, 400]    # far larger than the map
    boxes[1, 1] = [250, 10, 400, 60]        # right of the map: empty bins
    boxes[1, 2] = [8, 24, 40, 56]           # halves: 0.5 -> 1, 1.5 -> 2, 2.5 -> 3, 3.5 -> 4
    boxes[1, 3] = [-8, -24, 3, 5]           # negative halves: -0.5 -> -1, -1.5 -> -2
    _check_against_kernel(f, boxes, n, 1 / 16)


def test_ties_go_to_the_first_maximum_in_row_major_order():
    # ReLU-like features with few distinct values: most bins hold several equal maxima.
    rng = np.random.default_rng(3)
    f = np.maximum(rng.integers(-3, 3, (2, 8, 10, 4)), 0).astype(np.float32)
    boxes = _random_boxes(rng, 2, 10, -2, 9, 1, 12)
    _check_against_kernel(f, boxes, 7, 1.0)


@pytest.mark.parametrize("channel_block", [None, 2, 3, 8])
def test_channel_blocks_give_the_same_result(channel_block):
    rng = np.random.default_rng(4)
    f = rng.normal(size=(2, 7, 9, 5)).astype(np.float32)
    boxes = _random_boxes(rng, 2, 4, -20, 120, 4, 100)
    _check_against_kernel(f, boxes, 7, 1 / 16, channel_block=channel_block)


def test_hand_worked_bins_on_a_linear_map():
    # f(y, x) = 10 y + x on a 3 x 4 map, scale 1, output 2 x 2.
    # box [0, 0, 3, 2]: start (0, 0), end (3, 2): size_w = 4, size_h = 3; bin_w = 2, bin_h = 1.5:
    #   rows: p=0 floor(0)..ceil(1.5) = 0..2 -> {0, 1}; p=1 floor(1.5)..ceil(3) = 1..3 -> {1, 2};
    #   cols: q=0 {0, 1}; q=1 {2, 3}; the max is at the largest row and column:
    #   [[11, 13], [21, 23]].
    # box [10, 10, 12, 12]: starts at row/column 10, clipped to [3, 3] / [4, 4]: empty -> 0.
    # box [2, 1, 0, 0]: x end 0 < start 2 (malformed): one cell, bin = 0.5, every bin
    #   0..ceil(0.5) or floor(0.5)..ceil(1) = the single cell (1, 2): 12.
    # box [0.5, 0, 1.49, 0.5]: C round: x 0.5 -> 1 (numpy's round: 0), 1.49 -> 1; y 0 -> 0,
    #   0.5 -> 1: one column {1}, rows size 2, bin 1: p=0 {0}, p=1 {1}: [[1, 1], [11, 11]].
    y, x = np.mgrid[0:3, 0:4]
    f = (10.0 * y + x)[None, :, :, None].astype(np.float32)
    boxes = np.array([[[0, 0, 3, 2], [10, 10, 12, 12], [2, 1, 0, 0], [0.5, 0, 1.49, 0.5]]],
                     np.float32)
    got = np.asarray(_pool(jnp.asarray(f), boxes, output_size=2, spatial_scale=1.0))[0, ..., 0]
    np.testing.assert_array_equal(got[0], [[11, 13], [21, 23]])
    np.testing.assert_array_equal(got[1], [[0, 0], [0, 0]])
    np.testing.assert_array_equal(got[2], [[12, 12], [12, 12]])
    np.testing.assert_array_equal(got[3], [[1, 1], [11, 11]])
    # Gradient: box 0's bins take cells (1, 1), (1, 3), (2, 1), (2, 3) once each; the empty box
    # and the malformed box (no cell inside its [start, end]) give none; box 3's bins take
    # (0, 1) twice and (1, 1) twice. So cell (1, 1) gets 1 + 2 = 3.
    grad = np.asarray(jax.jit(jax.grad(lambda t: jnp.sum(roi_pool_per_image(t, boxes, 2, 1.0))))(
        jnp.asarray(f)))[0, ..., 0]
    want = np.zeros((3, 4))
    want[1, 1], want[1, 3], want[2, 1], want[2, 3], want[0, 1] = 3, 1, 1, 1, 2
    np.testing.assert_array_equal(grad, want)


def test_hand_worked_float32_last_bin_reaches_past_the_box():
    # A box of 57 cells (x 0 .. 56 at scale 1): bin = float32(57 / 7) = 8.142858 (above 57/7),
    # 7 * bin = 57.000004 in float32, so the last bin covers floor(6 * 8.142858) = 48 ..
    # ceil(57.000004) - 1 = 57: ten cells, one past the box's end 56. A value 100 at column 57
    # is that bin's maximum; the backward kernel gives it no gradient (57 > end 56). Exact
    # arithmetic (floor/ceil of p * 57 / 7) would stop at 56 and give 56.
    f = np.zeros((1, 1, 60, 1), np.float32)
    f[0, 0, :, 0] = np.arange(60) * 0.5
    f[0, 0, 57, 0] = 100.0
    boxes = np.array([[[0, 0, 56, 0]]], np.float32)
    got = np.asarray(_pool(jnp.asarray(f), boxes, output_size=7, spatial_scale=1.0))[0, 0, 0, :, 0]
    assert got[6] == 100.0 and got[5] == 24.0      # bin 5: floor(40.71)..ceil(48.86) - 1 = 48
    grad = np.asarray(jax.jit(jax.grad(lambda t: jnp.sum(roi_pool_per_image(t, boxes, 7, 1.0))))(
        jnp.asarray(f)))[0, 0, :, 0]
    assert grad[57] == 0.0 and grad[48] == 7.0     # cell 48 is bin 5's max in all 7 rows
    assert grad.sum() == 6 * 7                      # bins 0..5, seven rows each


def test_float32_bin_edges_match_numpy_float32():
    sizes = np.concatenate([np.arange(1, 1 << 14),
                            np.random.default_rng(5).integers(1 << 14, 1 << 23, 20000)])
    for n in [1, 2, 3, 5, 6, 7, 12, 14, 49, 127]:
        lo, hi = (np.asarray(a) for a in jax.jit(float32_bin_edges, static_argnums=1)(sizes, n))
        bin_ = sizes.astype(np.float32) / np.float32(n)
        p = np.arange(n, dtype=np.float32)
        np.testing.assert_array_equal(lo, np.floor(p * bin_[:, None]).astype(np.int64))
        np.testing.assert_array_equal(hi, np.ceil((p + 1) * bin_[:, None]).astype(np.int64))


def test_round_half_away_from_zero():
    x = np.array([0.5, 1.5, 2.5, -0.5, -2.5, 0.49999997, -0.49999997, 2.4999998, 3.0, -0.0,
                  1e7 + 1.0], np.float32)
    want = np.array([1, 2, 3, -1, -3, 0, 0, 2, 3, 0, 1e7 + 1.0], np.float32)
    np.testing.assert_array_equal(np.asarray(round_half_away_from_zero(jnp.asarray(x))), want)
    np.testing.assert_array_equal(round_half_away_from_zero(x, xp=np), want)


def test_bins_are_static_shape_under_vmap_and_no_gradient_reaches_boxes():
    rng = np.random.default_rng(6)
    f = rng.normal(size=(3, 2, 6, 7, 2)).astype(np.float32)
    boxes = _random_boxes(rng, 3, 2, -10, 100, 2, 80).reshape(3, 2, 1, 4)
    boxes = np.broadcast_to(boxes, (3, 2, 5, 4)).copy()
    vm = jax.jit(jax.vmap(lambda a, b: roi_pool_per_image(a, b, 7, 1 / 16)))(f, boxes)
    for i in range(3):
        np.testing.assert_array_equal(np.asarray(vm[i]),
                                      np.asarray(_pool(f[i], boxes[i], output_size=7,
                                                       spatial_scale=1 / 16)))
    gb = jax.jit(jax.grad(lambda b: jnp.sum(roi_pool_per_image(jnp.asarray(f[0]), b))))(boxes[0])
    assert not np.any(np.asarray(gb))
    bins = jax.jit(roi_pool_bins, static_argnums=(1, 2))(boxes[0], 6, 7)
    assert bins["y0"].shape == (2, 5, 7) and bins["start_x"].shape == (2, 5)
