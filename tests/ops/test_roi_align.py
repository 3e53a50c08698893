"""RoIAlign against a direct NumPy transcription of the torchvision CPU kernel."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.ops.roi_align import roi_align, roi_align_gather, roi_align_per_image

_STATIC = ("output_size", "spatial_scale", "sampling_ratio", "aligned", "method")
_roi_align_jit = jax.jit(roi_align, static_argnames=_STATIC)


def _bilinear_reference(fmap, y, x):
    """torchvision's bilinear_interpolate for one (H, W, C) map and one sample point."""
    height, width = fmap.shape[:2]
    if y < -1.0 or y > height or x < -1.0 or x > width:
        return np.zeros(fmap.shape[2], np.float64)
    y = max(y, 0.0)
    x = max(x, 0.0)
    y_low, x_low = int(y), int(x)
    if y_low >= height - 1:
        y_high = y_low = height - 1
        y = float(y_low)
    else:
        y_high = y_low + 1
    if x_low >= width - 1:
        x_high = x_low = width - 1
        x = float(x_low)
    else:
        x_high = x_low + 1
    ly, lx = y - y_low, x - x_low
    hy, hx = 1.0 - ly, 1.0 - lx
    return (hy * hx * fmap[y_low, x_low] + hy * lx * fmap[y_low, x_high]
            + ly * hx * fmap[y_high, x_low] + ly * lx * fmap[y_high, x_high])


def roi_align_reference(features, boxes, batch_idx, output_size, spatial_scale, sampling_ratio,
                        aligned):
    """Loops over RoIs, bins and samples, exactly as torchvision's roi_align_forward_kernel."""
    features = np.asarray(features, np.float64)
    out = np.zeros((len(boxes), output_size, output_size, features.shape[3]), np.float64)
    offset = 0.5 if aligned else 0.0
    for r, (box, b) in enumerate(zip(np.asarray(boxes, np.float64), batch_idx, strict=True)):
        start_w = box[0] * spatial_scale - offset
        start_h = box[1] * spatial_scale - offset
        end_w = box[2] * spatial_scale - offset
        end_h = box[3] * spatial_scale - offset
        roi_w, roi_h = end_w - start_w, end_h - start_h
        if not aligned:
            roi_w, roi_h = max(roi_w, 1.0), max(roi_h, 1.0)
        bin_h, bin_w = roi_h / output_size, roi_w / output_size
        count = sampling_ratio * sampling_ratio
        for ph in range(output_size):
            for pw in range(output_size):
                acc = np.zeros(features.shape[3], np.float64)
                for iy in range(sampling_ratio):
                    y = start_h + ph * bin_h + (iy + 0.5) * bin_h / sampling_ratio
                    for ix in range(sampling_ratio):
                        x = start_w + pw * bin_w + (ix + 0.5) * bin_w / sampling_ratio
                        acc += _bilinear_reference(features[b], y, x)
                out[r, ph, pw] = acc / count
    return out


def _random_boxes(rng, n, image_h, image_w):
    """A mix of boxes inside, on the border, partly/fully outside, tiny and huge (input px)."""
    kinds = rng.integers(0, 6, n)
    boxes = np.zeros((n, 4))
    for i, kind in enumerate(kinds):
        if kind == 0:  # inside
            x1, y1 = rng.uniform(0, image_w * 0.7), rng.uniform(0, image_h * 0.7)
            w, h = rng.uniform(0.05, 0.3) * image_w, rng.uniform(0.05, 0.3) * image_h
        elif kind == 1:  # touching the border
            w, h = rng.uniform(0.05, 0.5) * image_w, rng.uniform(0.05, 0.5) * image_h
            x1 = rng.choice([0.0, image_w - w])
            y1 = rng.choice([0.0, image_h - h])
        elif kind == 2:  # partly outside
            w, h = rng.uniform(0.1, 0.6) * image_w, rng.uniform(0.1, 0.6) * image_h
            x1 = rng.uniform(-w * 0.7, image_w - w * 0.3)
            y1 = rng.uniform(-h * 0.7, image_h - h * 0.3)
        elif kind == 3:  # fully outside (some within the -1 feature-pixel margin)
            w, h = rng.uniform(0.05, 0.4) * image_w, rng.uniform(0.05, 0.4) * image_h
            gap = rng.uniform(0, 0.3) * image_w
            x1 = rng.choice([-w - gap, image_w + gap])
            y1 = rng.uniform(-h, image_h)
        elif kind == 4:  # tiny, below one input pixel (and below one feature pixel)
            x1, y1 = rng.uniform(0, image_w), rng.uniform(0, image_h)
            w, h = rng.uniform(0, 1), rng.uniform(0, 1)
        else:  # huge, bigger than the image
            x1, y1 = rng.uniform(-image_w, 0), rng.uniform(-image_h, 0)
            w, h = rng.uniform(1.5, 3) * image_w, rng.uniform(1.5, 3) * image_h
        boxes[i] = [x1, y1, x1 + w, y1 + h]
    return boxes.astype(np.float32)


@pytest.mark.parametrize("aligned", [False, True])
@pytest.mark.parametrize(
    "spatial_scale,sampling_ratio,output_size",
    [(1.0 / 16, 2, 7), (0.25, 2, 5), (1.0, 3, 4), (0.5, 1, 3)])
def test_matches_torchvision_kernel_on_random_boxes(aligned, spatial_scale, sampling_ratio,
                                                    output_size):
    rng = np.random.default_rng(int(spatial_scale * 1000) + sampling_ratio + 10 * aligned)
    batch, fh, fw, channels = 2, 9, 11, 3
    image_h, image_w = fh / spatial_scale, fw / spatial_scale
    features = rng.standard_normal((batch, fh, fw, channels)).astype(np.float32)
    boxes = _random_boxes(rng, 36, image_h, image_w)
    batch_idx = rng.integers(0, batch, len(boxes)).astype(np.int32)
    expected = roi_align_reference(features, boxes, batch_idx, output_size, spatial_scale,
                                   sampling_ratio, aligned)
    for method in ("onehot_w_first", "onehot_h_first", "per_image"):
        got = _roi_align_jit(jnp.asarray(features), jnp.asarray(boxes), jnp.asarray(batch_idx),
                        output_size=output_size, spatial_scale=spatial_scale,
                        sampling_ratio=sampling_ratio, aligned=aligned, method=method)
        assert got.shape == (len(boxes), output_size, output_size, channels)
        np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-4, atol=1e-5,
                                   err_msg=method)


@pytest.mark.parametrize("aligned", [False, True])
def test_per_image_layout_matches_reference(aligned):
    rng = np.random.default_rng(21 + aligned)
    batch, fh, fw, channels, per_image, scale = 3, 7, 9, 2, 10, 0.25
    features = rng.standard_normal((batch, fh, fw, channels)).astype(np.float32)
    boxes = _random_boxes(rng, batch * per_image, fh / scale, fw / scale)
    batch_idx = np.repeat(np.arange(batch), per_image)
    expected = roi_align_reference(features, boxes, batch_idx, 4, scale, 2, aligned)
    fn = jax.jit(roi_align_per_image, static_argnames=("output_size", "spatial_scale", "aligned"))
    got = fn(jnp.asarray(features), jnp.asarray(boxes.reshape(batch, per_image, 4)),
             output_size=4, spatial_scale=scale, aligned=aligned)
    assert got.shape == (batch, per_image, 4, 4, channels)
    np.testing.assert_allclose(np.asarray(got).reshape(expected.shape), expected, rtol=1e-4,
                               atol=1e-5)


@pytest.mark.parametrize("aligned", [False, True])
@pytest.mark.parametrize("spatial_scale,sampling_ratio,output_size",
                         [(1.0, 2, 6), (0.25, 2, 5), (1.0 / 16, 3, 4), (0.5, 1, 3)])
def test_gather_form_matches_reference(aligned, spatial_scale, sampling_ratio, output_size):
    """roi_align_gather (the pixel branch's crops) against the NumPy transcription of the
    torchvision kernel, on the same mix of inside, border, outside, tiny and huge boxes."""
    rng = np.random.default_rng(31 + sampling_ratio + 7 * aligned + int(spatial_scale * 100))
    batch, fh, fw, channels, per_image = 2, 13, 10, 3, 18
    features = rng.standard_normal((batch, fh, fw, channels)).astype(np.float32)
    boxes = _random_boxes(rng, batch * per_image, fh / spatial_scale, fw / spatial_scale)
    batch_idx = np.repeat(np.arange(batch), per_image)
    expected = roi_align_reference(features, boxes, batch_idx, output_size, spatial_scale,
                                   sampling_ratio, aligned)
    fn = jax.jit(roi_align_gather, static_argnames=("output_size", "spatial_scale",
                                                     "sampling_ratio", "aligned"))
    got = fn(jnp.asarray(features), jnp.asarray(boxes.reshape(batch, per_image, 4)),
             output_size=output_size, spatial_scale=spatial_scale,
             sampling_ratio=sampling_ratio, aligned=aligned)
    assert got.shape == (batch, per_image, output_size, output_size, channels)
    np.testing.assert_allclose(np.asarray(got).reshape(expected.shape), expected, rtol=1e-4,
                               atol=1e-5)


def test_designed_cases():
    # A linear ramp f = y * 10 + x is reproduced exactly by bilinear sampling inside the map.
    fh, fw = 6, 8
    ramp = (np.arange(fh)[:, None] * 10.0 + np.arange(fw)[None, :]).astype(np.float32)
    features = jnp.asarray(ramp[None, :, :, None])
    # aligned=True, scale 1: box [0.5, 0.5, 2.5, 2.5] -> feature box [0, 2] x [0, 2]; 2x2 bins,
    # sample points of the ratio-1 grid at bin centres 0.5 and 1.5.
    got = _roi_align_jit(features, jnp.array([[0.5, 0.5, 2.5, 2.5]]), jnp.array([0]),
                         output_size=2, spatial_scale=1.0, sampling_ratio=1, aligned=True)
    np.testing.assert_allclose(np.asarray(got)[0, :, :, 0], [[5.5, 6.5], [15.5, 16.5]], atol=1e-5)
    # Fully outside by more than one feature pixel: all zeros.
    got = _roi_align_jit(features, jnp.array([[20.0, 20.0, 30.0, 30.0]]), jnp.array([0]),
                         output_size=2, spatial_scale=1.0, sampling_ratio=2)
    np.testing.assert_array_equal(np.asarray(got), 0.0)


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    features = jnp.asarray(rng.standard_normal((2, 5, 6, 2)), jnp.float32)
    boxes = jnp.asarray(_random_boxes(rng, 6, 5 * 4.0, 6 * 4.0))
    batch_idx = jnp.asarray(rng.integers(0, 2, 6), jnp.int32)
    cotangent = jnp.asarray(rng.standard_normal((6, 3, 3, 2)), jnp.float32)

    @jax.jit
    def loss(f):
        out = roi_align(f, boxes, batch_idx, output_size=3, spatial_scale=0.25, sampling_ratio=2)
        return jnp.vdot(out, cotangent)

    grad = np.asarray(jax.jit(jax.grad(loss))(features))
    # The op is linear in the features: the directional derivative is exact in float64 terms,
    # so central differences along random directions must match <grad, direction>.
    for seed in range(2):
        direction = jnp.asarray(np.random.default_rng(seed).standard_normal(features.shape),
                                jnp.float32)
        eps = 1e-2
        fd = (loss(features + eps * direction) - loss(features - eps * direction)) / (2 * eps)
        np.testing.assert_allclose(float(fd), float(np.vdot(grad, direction)), rtol=2e-3,
                                   atol=2e-3)
    # Element-wise: the gradient is the transposed linear map (jax.linear_transpose).
    transpose = jax.jit(jax.linear_transpose(
        lambda f: roi_align(f, boxes, batch_idx, output_size=3, spatial_scale=0.25), features))
    np.testing.assert_allclose(grad, np.asarray(transpose(cotangent)[0]), rtol=1e-5, atol=1e-5)
    # The per-image layout (RoIs grouped by image) has the same gradient as the generic one.
    grouped = jnp.repeat(jnp.arange(2, dtype=jnp.int32), 3)
    grad_generic = jax.jit(jax.grad(lambda f: jnp.vdot(
        roi_align(f, boxes, grouped, output_size=3, spatial_scale=0.25), cotangent)))(features)
    grad_per_image = jax.jit(jax.grad(lambda f: jnp.vdot(
        roi_align_per_image(f, boxes.reshape(2, 3, 4), output_size=3, spatial_scale=0.25),
        cotangent.reshape(2, 3, 3, 3, 2))))(features)
    np.testing.assert_allclose(np.asarray(grad_per_image), np.asarray(grad_generic), rtol=1e-5,
                               atol=1e-5)
    # No gradient reaches the boxes (torchvision semantics).
    box_grad = jax.jit(jax.grad(
        lambda b: jnp.sum(roi_align(features, b, batch_idx, 3, 0.25))))(boxes)
    np.testing.assert_array_equal(np.asarray(box_grad), 0.0)


def test_compiles_once_for_same_shapes():
    traces = []

    def fn(f, b, i):
        traces.append(1)
        return roi_align(f, b, i, output_size=3, spatial_scale=0.5)

    jitted = jax.jit(fn)
    rng = np.random.default_rng(0)
    for _ in range(3):
        f = jnp.asarray(rng.standard_normal((2, 4, 5, 3)), jnp.float32)
        b = jnp.asarray(_random_boxes(rng, 4, 8.0, 10.0))
        i = jnp.asarray(rng.integers(0, 2, 4), jnp.int32)
        jitted(f, b, i).block_until_ready()
    assert len(traces) == 1
    assert jitted._cache_size() == 1


def test_rejects_adaptive_sampling_ratio():
    with pytest.raises(ValueError):
        roi_align(jnp.zeros((1, 4, 4, 1)), jnp.zeros((1, 4)), jnp.zeros((1,), jnp.int32),
                  sampling_ratio=0)
    with pytest.raises(ValueError, match="sampling_ratio"):
        roi_align_gather(jnp.zeros((1, 4, 4, 1)), jnp.zeros((1, 1, 4)), sampling_ratio=0)
