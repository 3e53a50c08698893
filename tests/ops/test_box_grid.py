"""``ops.box_grid.resample_box_grid`` against a point-by-point NumPy transcription."""

import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.ops.box_grid import resample_box_grid


def _reference(m, src, dst, s):
    """One destination cell centre at a time: bilinear between the source cell centres
    (clamped to the first / last centre), 0 outside the source box."""
    g = m.shape[0]
    out = np.zeros((s, s, m.shape[-1]))
    sw, sh = src[2] - src[0], src[3] - src[1]
    for p in range(s):
        y = dst[1] + (p + 0.5) * (dst[3] - dst[1]) / s
        for q in range(s):
            x = dst[0] + (q + 0.5) * (dst[2] - dst[0]) / s
            if not (src[0] <= x <= src[2] and src[1] <= y <= src[3]):
                continue
            u = min(max((x - src[0]) / sw * g - 0.5, 0.0), g - 1.0)
            v = min(max((y - src[1]) / sh * g - 0.5, 0.0), g - 1.0)
            x0, y0 = int(np.floor(u)), int(np.floor(v))
            x1, y1 = min(x0 + 1, g - 1), min(y0 + 1, g - 1)
            fx, fy = u - x0, v - y0
            out[p, q] = ((1 - fy) * ((1 - fx) * m[y0, x0] + fx * m[y0, x1])
                         + fy * ((1 - fx) * m[y1, x0] + fx * m[y1, x1]))
    return out


def _box(rng):
    a = np.sort(rng.uniform(0, 100, (2, 2)), axis=0)
    return np.array([a[0, 0], a[0, 1], a[1, 0] + 1, a[1, 1] + 1])


def test_matches_the_transcription_on_random_boxes():
    rng = np.random.default_rng(0)
    for g, s, c in ((3, 5, 1), (7, 16, 2), (14, 9, 3)):   # one compile per shape
        n = 6
        src = np.stack([_box(rng) for _ in range(n)])
        dst = np.stack([_box(rng) if rng.uniform() < 0.5 else np.concatenate(
            [np.minimum(a[:2], _box(rng)[:2]), np.maximum(a[2:], _box(rng)[2:])])
            for a in src])
        m = rng.uniform(size=(n, g, g, c))
        got = np.asarray(resample_box_grid(jnp.asarray(m, jnp.float32),
                                           jnp.asarray(src, jnp.float32),
                                           jnp.asarray(dst, jnp.float32), s))
        for k in range(n):
            np.testing.assert_allclose(got[k], _reference(m[k], src[k], dst[k], s), atol=1e-5)


def test_the_same_grid_is_the_identity_and_batches_match():
    rng = np.random.default_rng(1)
    boxes = np.stack([_box(rng) for _ in range(6)]).reshape(2, 3, 4)
    m = rng.uniform(size=(2, 3, 5, 5, 2))
    got = np.asarray(resample_box_grid(jnp.asarray(m, jnp.float32),
                                       jnp.asarray(boxes, jnp.float32),
                                       jnp.asarray(boxes, jnp.float32), 5))
    np.testing.assert_allclose(got, m, atol=5e-5)
    # A destination box to the right of the source box sees nothing of it.
    src = np.array([[0.0, 0.0, 10.0, 10.0]])
    dst = np.array([[20.0, 0.0, 30.0, 10.0]])
    z = resample_box_grid(jnp.ones((1, 4, 4, 1)), jnp.asarray(src), jnp.asarray(dst), 3)
    assert float(jnp.max(jnp.abs(z))) == 0.0


def test_hand_worked_half_overlap():
    # Source 0..4 (2 cells, centres x = 1, 3) with values 0 | 1; destination 2..6 in 2 cells
    # (centres 3, 5): the first sits on the source's second centre (1), the second is outside.
    m = jnp.array([[[[0.0], [1.0]], [[0.0], [1.0]]]])
    got = resample_box_grid(m, jnp.array([[0.0, 0.0, 4.0, 4.0]]),
                            jnp.array([[2.0, 0.0, 6.0, 4.0]]), 2)
    np.testing.assert_allclose(np.asarray(got)[0, :, :, 0], [[1.0, 0.0], [1.0, 0.0]])


def test_rejects_non_square_maps():
    with pytest.raises(ValueError, match="square"):
        resample_box_grid(jnp.zeros((1, 3, 4, 1)), jnp.zeros((1, 4)), jnp.zeros((1, 4)), 2)
