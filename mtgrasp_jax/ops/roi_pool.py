"""Caffe RoIPool: max pooling over integer bins (the authors' relation-head pooling).

The authors' OP2L pools object and union boxes with ``_RoIPooling(7, 7, 1/16)``, the caffe /
py-faster-rcnn RoIPool CUDA kernel (``model/roi_pooling/src/roi_pooling_kernel.cu`` at
ZhangHanbo/Visual-Manipulation-Relationship-Network-Pytorch@a2f7b43). Per box and axis, with
``s = spatial_scale`` and ``n = output_size`` (everything the kernel computes in float32 / int):

* ``start = round(x1 * s)``, ``end = round(x2 * s)``, C ``round`` (half away from zero, NOT
  numpy's half-to-even);
* ``size = max(end - start + 1, 1)`` (an inclusive "+1" of one feature cell; a malformed box,
  ``end < start``, becomes one cell) and ``bin = float32(size) / float32(n)``;
* bin ``p`` covers the cells ``start + floor(p * bin) .. start + ceil((p + 1) * bin) - 1``
  (``p * bin`` rounded to float32 first), clipped to ``[0, H]`` (``[0, W]``); consecutive bins
  share a cell where ``bin`` is not an integer;
* the output is the maximum over the bin's cells, and 0 for an empty bin (the box outside the map).

Float32 detail kept: ``ceil(n * float32(size / n))`` exceeds ``size`` for some sizes (57, 114,
121, ...: 37443 of the sizes 1 .. 2^20 for n = 7), so the kernel's last bin then reaches one
cell past ``end``. This module reproduces the float32 edges with exact integer arithmetic
(:func:`float32_bin_edges`): XLA rewrites a division by a constant into a multiplication by its
reciprocal, which moves such edges.

Gradient: to the features only (the boxes get none), through the bin's arg-max cell, the kernel's
first maximum in row-major order (strict ``>`` from ``-FLT_MAX``), as its backward kernel does.
That kernel also gives a cell a box's gradient only if the cell lies inside the box's unclipped
``[start, end]`` (inclusive) on both axes: so no gradient from the extra last-bin cell above, nor
from a malformed box at all. Both are reproduced. The backward's other float32 test, the
"feasible bins" ``floor(u / bin) .. ceil((u + 1) / bin)`` of a cell at offset u, is not
evaluated: it admits every bin that pooled the cell (checked in float32 for every output size
1..16 and box size 1..2048 cells), so it drops nothing.

Implementation (static shapes, no loop over boxes; jit and vmap compatible): a 2-D sparse table.
For every ``2^j x 2^k`` window (``2^j <= H``, ``2^k <= W``) and every top-left cell, the table
holds the window's maximum and the flat index ``h * W + w`` of its first (row-major) arg-max:
built by ``log2 W`` pairwise steps along x, then ``log2 H`` along y on all of them. A bin of
``Lh x Lw`` cells is then covered by the four ``2^j x 2^k`` windows (``j = floor(log2 Lh)``,
``k = floor(log2 Lw)``) anchored at its four corners, and its arg-max is the best of the four
table entries (ties: the smaller flat index, i.e. row-major first). The values come from one
gather of the features at the arg-max indices, so the gradient is that gather's scatter-add.
Nothing of size (N, n, H, W, C) is formed: the table is ``floor(log2 H + 1) * floor(log2 W + 1)``
copies of the (B, H, W, C) map, values and int32 indices, built per block of ``channel_block``
channels (``lax.map``) to bound that memory.

Cost: see :func:`roi_pool_per_image` (measured on CPU only; no GPU was available to measure).

Boxes are x1y1x2y2 input (canvas) pixels, 0-based continuous (``docs/conventions.md``); the
kernel's integer cells are the feature cells ``round(x * s)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Feature-cell coordinates are clipped to +-_COORD_LIMIT before the integer arithmetic (sizes then
# stay below 2^23, where :func:`float32_bin_edges` is exact); 2^21 cells is 32M pixels at 1/16.
_COORD_LIMIT = 1 << 21


def round_half_away_from_zero(x, xp=jnp):
    """C's ``round``: nearest integer, halves away from zero: 2.5 -> 3, -2.5 -> -3,
    0.49999997 -> 0.

    ``x``: float array; returns the same dtype. Exact (``x - trunc(x)`` is exact in floating
    point), unlike ``floor(x + 0.5)``, which rounds 0.49999997 up in float32.
    """
    t = xp.trunc(x)
    return t + xp.where(xp.abs(x - t) >= 0.5, xp.sign(x), xp.zeros_like(x))


def _bit_length(x):
    """int32 (...) >= 0 -> number of significant bits (0 for 0)."""
    return 32 - jax.lax.clz(x)


def float32_bin_edges(size, output_size: int):
    """The kernel's bin offsets ``floor(float32(p) * b)`` and ``ceil(float32(p + 1) * b)``.

    ``b = float32(size) / float32(output_size)`` and each product are rounded to float32 (round
    to nearest even) exactly as IEEE float32 does, but computed with int32 arithmetic so that no
    compiler rewrite of the division can change them.

    Args:
      size: int32 (...), ``1 <= size < 2^23`` (cells of a box along one axis).
      output_size: static int in ``[1, 127]``.
    Returns:
      lo, hi: int32 (..., output_size); bin p covers offsets ``lo[p] <= u < hi[p]``.
    """
    n = int(output_size)
    if not 1 <= n <= 127:
        raise ValueError(f"output_size must be in [1, 127], got {n}")
    size = jnp.asarray(size, jnp.int32)
    top = n.bit_length() + 23                    # bit length of n << 23
    # b = m * 2^-t with m the 24-bit significand: normalise size << t into [n 2^23, n 2^24).
    t = top - _bit_length(size)
    t = t + ((size << t) < (n << 23)).astype(jnp.int32)
    a = size << t                                # < n 2^24 < 2^31
    q = a // n
    r = a - q * n
    m = q + ((2 * r > n) | ((2 * r == n) & ((q & 1) == 1))).astype(jnp.int32)  # <= 2^24
    # float32(k * b) = round k * m to 24 significant bits (k * m <= 127 * 2^24 < 2^31).
    k = jnp.arange(n + 1, dtype=jnp.int32)
    prod = m[..., None] * k
    sh = jnp.maximum(_bit_length(prod) - 24, 0)
    shs = jnp.maximum(sh, 1)
    low = prod & ((1 << shs) - 1)
    half = 1 << (shs - 1)
    kept = prod >> shs
    kept = kept + ((low > half) | ((low == half) & ((kept & 1) == 1))).astype(jnp.int32)
    prod = jnp.where(sh > 0, kept << shs, prod)
    t = t[..., None]
    fl = prod >> t
    ce = fl + ((prod & ((1 << t) - 1)) != 0).astype(jnp.int32)
    return fl[..., :n], ce[..., 1:]


def roi_pool_bins(boxes, feature_height: int, feature_width: int, output_size: int = 7,
                  spatial_scale: float = 1.0 / 16):
    """The kernel's integer bins of boxes (...,  4) x1y1x2y2 input pixels.

    Returns a dict of int32 arrays (``...`` = the boxes' leading shape, n = output_size):
      ``y0, y1`` (..., n): rows ``y0 <= h < y1`` of bin row p, clipped to [0, feature_height];
      ``x0, x1`` (..., n): columns, clipped to [0, feature_width];
      ``start_y, end_y, start_x, end_x`` (...): the rounded, unclipped corners (the backward
      kernel's ``[start, end]`` box).
    A bin (p, q) is empty when ``y1[p] <= y0[p]`` or ``x1[q] <= x0[q]``.
    """
    boxes = jax.lax.stop_gradient(jnp.asarray(boxes, jnp.float32))
    cells = round_half_away_from_zero(boxes * jnp.float32(spatial_scale))
    cells = jnp.clip(cells, -_COORD_LIMIT, _COORD_LIMIT).astype(jnp.int32)
    sx, sy, ex, ey = (cells[..., i] for i in range(4))

    def axis(start, end, length):
        lo, hi = float32_bin_edges(jnp.maximum(end - start + 1, 1), output_size)
        return (jnp.clip(lo + start[..., None], 0, length),
                jnp.clip(hi + start[..., None], 0, length))

    y0, y1 = axis(sy, ey, feature_height)
    x0, x1 = axis(sx, ex, feature_width)
    return dict(y0=y0, y1=y1, x0=x0, x1=x1, start_y=sy, end_y=ey, start_x=sx, end_x=ex)


def _levels(length: int) -> int:
    """Number of power-of-two window sizes 1, 2, 4, ... <= length."""
    return max(int(length), 1).bit_length()


def _combine(va, ia, vb, ib):
    """Of two (value, flat index) candidates keep the larger value; ties: the smaller index."""
    take_b = (vb > va) | ((vb == va) & (ib < ia))
    return jnp.where(take_b, vb, va), jnp.where(take_b, ib, ia)


def _halve(v, i, d, axis):
    """One sparse-table step along ``axis``: window [x, x + 2d) from [x, x + d) and [x + d, x + 2d).

    Positions whose doubled window does not fit keep their old entry (they are never queried).
    """
    length = v.shape[axis]
    lead = lambda a, lo, hi: jax.lax.slice_in_dim(a, lo, hi, axis=axis)
    nv, ni = _combine(lead(v, 0, length - d), lead(i, 0, length - d),
                      lead(v, d, length), lead(i, d, length))
    return (jnp.concatenate([nv, lead(v, length - d, length)], axis=axis),
            jnp.concatenate([ni, lead(i, length - d, length)], axis=axis))


def _sparse_table(features):
    """features (B, H, W, C) -> values, indices (Ly * Lx * B * H * W, C): entry
    ``((j * Lx + k) * B + b) * H * W + h * W + w`` is the max and the first (row-major) arg-max
    ``h' * W + w'`` over the window ``[h, h + 2^j) x [w, w + 2^k)`` of image b."""
    b, h, w, c = features.shape
    ly, lx = _levels(h), _levels(w)
    flat = jnp.arange(h * w, dtype=jnp.int32).reshape(1, h, w, 1)
    v, i = features, jnp.broadcast_to(flat, features.shape)
    xs = [(v, i)]
    for k in range(1, lx):
        v, i = _halve(v, i, 1 << (k - 1), axis=2)
        xs.append((v, i))
    v = jnp.stack([a for a, _ in xs])            # (Lx, B, H, W, C)
    i = jnp.stack([a for _, a in xs])
    ys = [(v, i)]
    for j in range(1, ly):
        v, i = _halve(v, i, 1 << (j - 1), axis=2)
        ys.append((v, i))
    v = jnp.stack([a for a, _ in ys])            # (Ly, Lx, B, H, W, C)
    i = jnp.stack([a for _, a in ys])
    return v.reshape(-1, c), i.reshape(-1, c)


def _query_rows(bins, batch: int, height: int, width: int):
    """Table rows of the four corner windows of every bin: (B, N, n, n, 4) int32, and the
    (B, N, n, n) empty mask."""
    lx = _levels(width)
    y0, y1, x0, x1 = bins["y0"], bins["y1"], bins["x0"], bins["x1"]     # (B, N, n)
    log2 = jnp.asarray([max(m, 1).bit_length() - 1 for m in range(max(height, width) + 1)],
                       jnp.int32)

    def axis(lo, hi, length):
        lvl = log2[jnp.clip(hi - lo, 1, length)]
        a = jnp.clip(lo, 0, length - 1)
        z = jnp.clip(hi - (1 << lvl), 0, length - 1)
        return lvl, a, z

    jy, ya, yz = axis(y0, y1, height)
    kx, xa, xz = axis(x0, x1, width)
    bidx = jnp.arange(batch, dtype=jnp.int32)[:, None, None, None]
    level = jy[..., :, None] * lx + kx[..., None, :]                     # (B, N, n, n)
    base = (level * batch + bidx) * (height * width)
    rows = [base + yy[..., :, None] * width + xx[..., None, :]
            for yy in (ya, yz) for xx in (xa, xz)]
    empty = (y1 <= y0)[..., :, None] | (x1 <= x0)[..., None, :]
    return jnp.stack(rows, axis=-1), empty


def _argmax_indices(features, rows):
    """features (B, H, W, C) (one channel block), rows (B, N, n, n, 4) -> (B, N, n, n, C) int32
    flat ``h * W + w`` of each bin's first arg-max."""
    tv, ti = _sparse_table(features)
    best_v = best_i = None
    for r in range(4):
        v = jnp.take(tv, rows[..., r], axis=0, mode="clip")
        i = jnp.take(ti, rows[..., r], axis=0, mode="clip")
        if best_v is None:
            best_v, best_i = v, i
        else:
            best_v, best_i = _combine(best_v, best_i, v, i)
    return best_i


def roi_pool_per_image(features, boxes, output_size: int = 7, spatial_scale: float = 1.0 / 16,
                       channel_block: int | None = 128):
    """Caffe RoIPool (the authors' ``_RoIPooling``) of boxes grouped per image.

    Args:
      features: (B, H, W, C) NHWC feature map (float).
      boxes: (B, N, 4) x1y1x2y2 input (canvas) pixels; ``boxes[b]`` pool image b.
      output_size: static int n, bins per side (7).
      spatial_scale: feature cells per input pixel (1/16).
      channel_block: static; the sparse table is built for this many channels at a time
        (``lax.map`` over blocks; channels padded to a multiple); ``None``: all at once.
    Returns:
      (B, N, n, n, C) in the features' dtype, bins (row p, column q): the maximum of the
      features over the bin's cells (module docstring), 0 for an empty bin. Gradient: to
      ``features`` at each bin's first arg-max (masked as the authors' backward kernel does),
      none to ``boxes``. NaN features are not handled as the kernel does.

    Cost, measured for a (2, 38, 50, 1024) float32 map, 2 x 100 boxes, 7 x 7, jit, warm, on the
    shared (loaded) 2-core CPU, XLA's temp memory from ``compiled.memory_analysis()``:

    ===================  ==============  ==================  ===============
    channel_block        forward         forward + backward  temp (fwd, f+b)
    ===================  ==============  ==================  ===============
    128 (default)        0.5 - 1.4 s     0.8 - 1.4 s         290, 301 MiB
    64                   0.5 - 0.8 s     1.2 s               144, 230 MiB
    None (all 1024)      1.8 - 3.3 s     2.4 - 3.7 s         1959, 1981 MiB
    RoIAlignAvg, same    0.34 s          0.69 s              248, 417 MiB
    ===================  ==============  ==================  ===============

    The table (6 x 6 levels for 38 x 50) is 36 x B x H x W x ``channel_block`` x 8 bytes per
    block; it is not kept for the backward pass, which holds the (B, N, n, n, C) int32 arg-max
    indices only and scatter-adds the output gradient at them. Not measured on a GPU.
    """
    b, h, w, c = features.shape
    n = boxes.shape[1]
    bins = roi_pool_bins(boxes, h, w, output_size, spatial_scale)
    rows, empty = _query_rows(bins, b, h, w)
    feats = jax.lax.stop_gradient(features)
    if channel_block is None or channel_block >= c:
        idx = _argmax_indices(feats, rows)
    else:
        g = -(-c // channel_block)
        pad = g * channel_block - c
        blocks = jnp.pad(feats, ((0, 0), (0, 0), (0, 0), (0, pad)))
        blocks = jnp.moveaxis(blocks.reshape(b, h, w, g, channel_block), 3, 0)
        idx = jax.lax.map(lambda f: _argmax_indices(f, rows), blocks)  # (G, B, N, n, n, cb)
        idx = jnp.moveaxis(idx, 0, -2).reshape(b, n, output_size, output_size, g * channel_block)
        idx = idx[..., :c]
    flat_idx = idx.reshape(b, n * output_size * output_size, c)
    vals = jnp.take_along_axis(features.reshape(b, h * w, c), flat_idx, axis=1, mode="clip")
    vals = vals.reshape(b, n, output_size, output_size, c)
    # The backward kernel's "cell inside [start, end]" test on the arg-max cell.
    ah, aw = idx // w, idx % w
    inside_y = ((ah >= bins["start_y"][:, :, None, None, None])
                & (ah <= bins["end_y"][:, :, None, None, None]))
    inside_x = ((aw >= bins["start_x"][:, :, None, None, None])
                & (aw <= bins["end_x"][:, :, None, None, None]))
    vals = jnp.where(inside_y & inside_x, vals, jax.lax.stop_gradient(vals))
    return jnp.where(empty[..., None], jnp.zeros((), vals.dtype), vals)
