"""RoIAlign with torchvision's semantics, as separable bilinear weight matrices.

Boxes are ``(x1, y1, x2, y2)`` in continuous, 0-based input-image pixels (the convention of
``mtgrasp_jax.geometry.boxes``); ``spatial_scale`` maps them to feature-map pixels, where
feature cell ``(h, w)`` is sampled at the continuous point ``(y, x) = (h, w)``.

Why separable: a torchvision bilinear sample at ``(y, x)`` weights feature cell ``(h, w)`` by
``ky(y, h) * kx(x, w)``, and its validity test (``y < -1 or y > H or x < -1 or x > W`` gives 0) is
also a product of a ``y`` and an ``x`` indicator. So the average over the ``ratio x ratio``
samples of a bin factorises into ``Wy[r, p, h] * Wx[r, q, w]`` and the output is

    out[r, p, q, c] = sum_{h, w} Wy[r, p, h] Wx[r, q, w] features[batch_idx[r], h, w, c]

which is two dense contractions (no gathers, no scatters in the backward pass). In
:func:`roi_align` (arbitrary ``batch_idx``) the batch index is folded into the first weight matrix
as a one-hot over images, so that contraction is a single ``(R * out, B * W) @ (B * W, H * C)``
matmul and ``features[batch_idx]`` (R, H, W, C) is never materialised. :func:`roi_align_per_image`
takes boxes grouped per image, (B, N, 4), and batches the first matmul over images instead (half
the work for B = 2). :func:`roi_align_gather` gives the same result by gathering each sample's
four neighbours, the cheaper form for a large map with few channels and no gradient (the
relation pixel branch's crops of the RGB image). The largest intermediate of the contractions
is (R, out, H, C): 558 MB in fp32 for R = 512, out = 7 and (2, 38, 50, 1024) features; XLA's
temp allocation for forward + backward is 0.66 GB.

Measured on the 2-core CPU machine (benchmarks/ops.py, 2 x 256 RoIs on (2, 38, 50, 1024), noisy
because the machine was shared): ``roi_align_per_image`` 0.33-0.6 s forward, about the same for
forward + backward; ``roi_align`` (``method="onehot_w_first"``, the default) 1.2-1.5x that; the
H-first order and a static per-image loop (``"onehot_h_first"``, ``"per_image"``) were slower in
the backward pass; splitting the RoIs into chunks did not help.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _axis_samples(start, bin_size, output_size, sampling_ratio, size):
    """The sample coordinates of one axis: (clamped coord, inside), each (R, out, ratio).

    Same operation order as the torchvision kernel: ``start + p * bin + (s + 0.5) * bin /
    ratio``; a sample outside ``[-1, size]`` contributes 0 (``inside`` False); the others are
    clamped to ``[0, size - 1]``, where torchvision's two-tap interpolation equals the tent
    ``1 - |y - h|`` (both corners on the last row at ``size - 1``).
    """
    p = jnp.arange(output_size, dtype=jnp.float32)
    s = jnp.arange(sampling_ratio, dtype=jnp.float32)
    start = start[:, None, None]
    bin_size = bin_size[:, None, None]
    coord = (start + p[None, :, None] * bin_size
             + (s[None, None, :] + 0.5) * bin_size / sampling_ratio)
    inside = (coord >= -1.0) & (coord <= size)
    return jnp.clip(coord, 0.0, size - 1.0), inside


def _axis_weights(start, bin_size, output_size, sampling_ratio, size):
    """Bilinear weights of one axis, averaged over the samples of each bin.

    Args:
      start: (R,) RoI start on this axis, in feature pixels (after scale and offset).
      bin_size: (R,) bin size on this axis, in feature pixels.
      output_size: number of bins on this axis (static).
      sampling_ratio: samples per bin on this axis (static, > 0).
      size: feature-map extent on this axis (static).
    Returns:
      (R, output_size, size) float32; row ``[r, p]`` holds the weight of every feature row (or
      column) in bin ``p``, already divided by ``sampling_ratio``.
    """
    coord, inside = _axis_samples(start, bin_size, output_size, sampling_ratio, size)
    grid = jnp.arange(size, dtype=jnp.float32)
    w = jnp.maximum(1.0 - jnp.abs(coord[..., None] - grid), 0.0)  # (R, out, ratio, size)
    w = jnp.where(inside[..., None], w, 0.0)
    return w.sum(axis=2) / sampling_ratio


def _roi_frames(boxes, spatial_scale, aligned):
    """(R, 4) input-pixel boxes -> (x1, y1, roi_w, roi_h), each (R,), in feature pixels."""
    boxes = jax.lax.stop_gradient(jnp.asarray(boxes, jnp.float32))
    offset = 0.5 if aligned else 0.0
    x1 = boxes[:, 0] * spatial_scale - offset
    y1 = boxes[:, 1] * spatial_scale - offset
    roi_w = boxes[:, 2] * spatial_scale - offset - x1
    roi_h = boxes[:, 3] * spatial_scale - offset - y1
    if not aligned:
        roi_w = jnp.maximum(roi_w, 1.0)
        roi_h = jnp.maximum(roi_h, 1.0)
    return x1, y1, roi_w, roi_h


def roi_align_weights(boxes, feature_height, feature_width, output_size=7, spatial_scale=1.0 / 16,
                      sampling_ratio=2, aligned=False):
    """Separable RoIAlign weights.

    Args:
      boxes: (R, 4) x1y1x2y2 in input pixels.
      feature_height, feature_width: static feature-map size H, W.
      output_size, spatial_scale, sampling_ratio, aligned: as in :func:`roi_align`.
    Returns:
      wy: (R, out, H) and wx: (R, out, W) float32, each including the 1/ratio of its axis, so
      ``out[r, p, q] = sum_{h, w} wy[r, p, h] wx[r, q, w] f[h, w]``.
    """
    if sampling_ratio <= 0:
        raise ValueError(f"sampling_ratio must be a static positive int, got {sampling_ratio}")
    x1, y1, roi_w, roi_h = _roi_frames(boxes, spatial_scale, aligned)
    wy = _axis_weights(y1, roi_h / output_size, output_size, sampling_ratio, feature_height)
    wx = _axis_weights(x1, roi_w / output_size, output_size, sampling_ratio, feature_width)
    return wy, wx


def _second_axis(w2, t):
    """out[r, p, q, c] = sum_k w2[r, p, k] t[r, q, k, c] for w2 (R, out, K), t (R, out, K, C).

    Done as a matmul batched over (r, q) with ``w2`` broadcast over q, so each small matmul
    contracts the major axis of its ``t`` slice; a plain ``einsum("rpk,rqkc->rpqc")`` made XLA:CPU
    transpose the large ``t`` and ran about 5x slower.
    """
    r, out, k = w2.shape
    w2b = jnp.broadcast_to(w2[:, None], (r, out, out, k))  # (r, q, p, k)
    return jnp.einsum("rqpk,rqkc->rqpc", w2b, t).transpose(0, 2, 1, 3)


def _contract_onehot_w_first(features, wy, wx, batch_idx):
    # (R*out, B*W) @ (B*W, H*C) -> (R, q, H, C), then contract H. Intermediate R*out*H*C.
    b, h, w, c = features.shape
    r, out, _ = wx.shape
    onehot = jax.nn.one_hot(batch_idx, b, dtype=wx.dtype)  # (R, B)
    wxb = (wx[:, :, None, :] * onehot[:, None, :, None]).reshape(r * out, b * w)
    ft = jnp.transpose(features, (0, 2, 1, 3)).reshape(b * w, h * c)
    t = (wxb.astype(features.dtype) @ ft).reshape(r, out, h, c)
    return _second_axis(wy.astype(features.dtype), t)


def _contract_onehot_h_first(features, wy, wx, batch_idx):
    # (R*out, B*H) @ (B*H, W*C) -> (R, p, W, C), then contract W. Intermediate R*out*W*C.
    b, h, w, c = features.shape
    r, out, _ = wy.shape
    onehot = jax.nn.one_hot(batch_idx, b, dtype=wy.dtype)
    wyb = (wy[:, :, None, :] * onehot[:, None, :, None]).reshape(r * out, b * h)
    t = (wyb.astype(features.dtype) @ features.reshape(b * h, w * c)).reshape(r, out, w, c)
    # t is indexed (r, p, w, c): contract w with p as the broadcast axis, output (r, p, q, c).
    return _second_axis(wx.astype(features.dtype), t).transpose(0, 2, 1, 3)


def _contract_per_image(features, wy, wx, batch_idx):
    # Static loop over the B images; RoIs of other images get zero weights (B x the matmul work).
    b, h, w, c = features.shape
    r, out, _ = wx.shape
    total = None
    for i in range(b):
        wxi = jnp.where((batch_idx == i)[:, None, None], wx, 0.0).astype(features.dtype)
        fi = jnp.transpose(features[i], (1, 0, 2)).reshape(w, h * c)
        t = (wxi.reshape(r * out, w) @ fi).reshape(r, out, h, c)
        o = _second_axis(wy.astype(features.dtype), t)
        total = o if total is None else total + o
    return total


def contract_grouped(features, wy, wx):
    # wy (B, N, out, H), wx (B, N, out, W): RoIs already grouped per image, so the first
    # contraction is a matmul batched over images, (N*out, W) @ (W, H*C) each: half the work of
    # the one-hot form for B = 2 and no masking.
    b, h, w, c = features.shape
    _, n, out, _ = wx.shape
    ft = jnp.transpose(features, (0, 2, 1, 3)).reshape(b, w, h * c)
    t = jnp.einsum("bmw,bwk->bmk", wx.reshape(b, n * out, w).astype(features.dtype), ft)
    t = t.reshape(b * n, out, h, c)
    return _second_axis(wy.reshape(b * n, out, h).astype(features.dtype), t)


_CONTRACTIONS = {
    "onehot_w_first": _contract_onehot_w_first,
    "onehot_h_first": _contract_onehot_h_first,
    "per_image": _contract_per_image,
}


def roi_align(features, boxes, batch_idx, output_size=7, spatial_scale=1.0 / 16, sampling_ratio=2,
              aligned=False, method="onehot_w_first"):
    """RoIAlign (He et al. 2017) with exactly the semantics of ``torchvision.ops.roi_align``.

    Args:
      features: (B, H, W, C) NHWC float feature map.
      boxes: (R, 4) x1y1x2y2 in input-image pixels (continuous, 0-based). No gradient flows to
        the boxes (as in torchvision); gradients flow to ``features``.
      batch_idx: (R,) int32 image index of each box in ``[0, B)``.
      output_size: static int, the output is ``output_size x output_size`` bins.
      spatial_scale: input pixels -> feature pixels factor (1/16 for a stride-16 C4 map).
      sampling_ratio: static int > 0, samples per bin along each axis (torchvision's adaptive
        ``sampling_ratio <= 0`` is data-dependent and not supported).
      aligned: torchvision's ``aligned`` flag (see below).
      method: which contraction to use; all give the same result (see ``benchmarks/ops.py``).

    Semantics (those of the torchvision CPU/CUDA kernel), per box, on each axis:
      * ``start = x1 * spatial_scale - offset``, ``end = x2 * spatial_scale - offset`` with
        ``offset = 0.5`` if ``aligned`` else 0 (aligned: a feature cell's value sits at its
        centre, pixel-exact sampling).
      * ``size = end - start``, floored at 1 when not aligned (not floored when aligned);
        ``bin = size / output_size``.
      * sample ``i`` of bin ``p`` is at ``start + p * bin + (i + 0.5) * bin / sampling_ratio``.
      * a sample with ``y < -1`` or ``y > H`` (or ``x < -1`` or ``x > W``) contributes 0;
        otherwise its coordinate is clamped to ``[0, H - 1]`` (``[0, W - 1]``) and it is
        bilinearly interpolated between the neighbouring cells.
      * a bin's value is the mean over its ``sampling_ratio ** 2`` samples (zeros included).

    Returns:
      (R, output_size, output_size, C) in ``features.dtype``; ``[r, p, q]`` is the bin at row
      ``p`` (y) and column ``q`` (x).
    """
    _, h, w, _ = features.shape
    batch_idx = jnp.asarray(batch_idx, jnp.int32)
    wy, wx = roi_align_weights(boxes, h, w, output_size, spatial_scale, sampling_ratio, aligned)
    return _CONTRACTIONS[method](features, wy, wx, batch_idx)


def roi_align_per_image(features, boxes, output_size=7, spatial_scale=1.0 / 16, sampling_ratio=2,
                        aligned=False):
    """:func:`roi_align` for a fixed number of RoIs per image (the detector's layout).

    Args:
      features: (B, H, W, C) NHWC float.
      boxes: (B, N, 4) x1y1x2y2 in input pixels; ``boxes[b]`` are sampled from image ``b``.
      output_size, spatial_scale, sampling_ratio, aligned: as in :func:`roi_align` (same
        torchvision semantics; no gradient to the boxes).
    Returns:
      (B, N, output_size, output_size, C). Equal to ``roi_align(features, boxes.reshape(-1, 4),
      repeat(arange(B), N))`` reshaped, but the first contraction is batched per image instead
      of one-hot over images (about 1.5-2x faster for B = 2 on XLA:CPU, see benchmarks/ops.py).
    """
    b, h, w, c = features.shape
    n = boxes.shape[1]
    wy, wx = roi_align_weights(boxes.reshape(b * n, 4), h, w, output_size, spatial_scale,
                               sampling_ratio, aligned)
    out = contract_grouped(features, wy.reshape(b, n, output_size, h),
                            wx.reshape(b, n, output_size, w))
    return out.reshape(b, n, output_size, output_size, c)


def _axis_taps(start, bin_size, output_size, sampling_ratio, size):
    """The two bilinear taps of each sample of one axis: indices (R, out * ratio * 2) int32 and
    weights (R, out * ratio * 2) float32 (0 for samples outside, each divided by ``ratio``)."""
    coord, inside = _axis_samples(start, bin_size, output_size, sampling_ratio, size)
    low = jnp.floor(coord)
    frac = coord - low
    low = low.astype(jnp.int32)
    high = jnp.minimum(low + 1, size - 1)
    idx = jnp.stack([low, high], axis=-1)
    w = jnp.stack([1.0 - frac, frac], axis=-1) * inside[..., None] / sampling_ratio
    r = coord.shape[0]
    return idx.reshape(r, -1), w.reshape(r, -1)


def roi_align_gather(features, boxes, output_size=7, spatial_scale=1.0 / 16, sampling_ratio=2,
                     aligned=False):
    """:func:`roi_align_per_image` computed by gathering each sample's four neighbours.

    Same arguments, semantics and result (B, N, out, out, C) as :func:`roi_align_per_image`.
    It reads ``(out * ratio * 2) ** 2`` cells per RoI and channel where the separable
    contractions touch every row and column of the map, so it is the cheaper form when the
    map is large and has few channels and no gradient is needed (the relation pixel branch's
    crops of the RGB image: (4, 320, 320, 3) with 20 union boxes per image at 24 x 24 cost
    about 1.3 GFLOP as contractions). Gradients do flow to ``features`` (a scatter-add), but
    the separable form is the one to differentiate on XLA:CPU.
    """
    if sampling_ratio <= 0:
        raise ValueError(f"sampling_ratio must be a static positive int, got {sampling_ratio}")
    b, h, w, c = features.shape
    n = boxes.shape[1]
    x1, y1, roi_w, roi_h = _roi_frames(boxes.reshape(b * n, 4), spatial_scale, aligned)
    yi, wy = _axis_taps(y1, roi_h / output_size, output_size, sampling_ratio, h)
    xi, wx = _axis_taps(x1, roi_w / output_size, output_size, sampling_ratio, w)
    img = jnp.repeat(jnp.arange(b, dtype=jnp.int32), n)
    flat = (img[:, None, None] * h + yi[:, :, None]) * w + xi[:, None, :]  # (R, Sy, Sx)
    vals = features.reshape(b * h * w, c)[flat]                            # (R, Sy, Sx, C)
    weights = (wy[:, :, None] * wx[:, None, :]).astype(features.dtype)
    k = sampling_ratio * 2
    v = (vals * weights[..., None]).reshape(b * n, output_size, k, output_size, k, c)
    return v.sum(axis=(2, 4)).reshape(b, n, output_size, output_size, c)
