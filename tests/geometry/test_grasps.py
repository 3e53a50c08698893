"""Grasp rectangles: the angle convention, corner round trips and paper Eq. 1."""

import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.geometry import grasps


def _random_rects(rng, n):
    return np.stack([rng.uniform(0, 300, n), rng.uniform(0, 300, n), rng.uniform(2, 80, n),
                     rng.uniform(2, 40, n), rng.uniform(-89.999, 90, n)], axis=1)


def test_angle_convention_hand_worked():
    # p1 -> p2 points along +x: theta 0; w along x, h along y.
    c = np.array([[0, 0], [10, 0], [10, 4], [0, 4]], float)
    np.testing.assert_allclose(grasps.corners_to_rect(c), [5, 2, 10, 4, 0], atol=1e-12)
    # p1 -> p2 points down the image (+y): theta +90 (clockwise on screen).
    c = np.array([[0, 0], [0, 10], [-4, 10], [-4, 0]], float)
    np.testing.assert_allclose(grasps.corners_to_rect(c), [-2, 5, 10, 4, 90], atol=1e-12)
    # p1 -> p2 pointing up-right at 45 degrees on screen: y decreases, theta -45.
    s = np.sqrt(0.5)
    c = np.array([[0, 0], [10 * s, -10 * s], [10 * s + 2 * s, -10 * s + 2 * s], [2 * s, 2 * s]])
    np.testing.assert_allclose(grasps.corners_to_rect(c)[2:], [10, 2, -45], atol=1e-9)
    # Opposite direction is the same rectangle: theta 180 -> 0 and -90 -> 90.
    np.testing.assert_allclose(grasps.normalize_angle(np.array([180.0, -90.0, 90.0, -270.0])),
                               [0, 90, 90, 90])


def test_rect_corners_round_trip_random():
    rng = np.random.default_rng(0)
    r = _random_rects(rng, 500)
    c = grasps.rect_to_corners(r)
    np.testing.assert_allclose(grasps.corners_to_rect(c), r, atol=1e-9)
    # Edges: p2 - p1 has length w along theta, p3 - p2 length h.
    e12 = c[:, 1] - c[:, 0]
    np.testing.assert_allclose(np.linalg.norm(e12, axis=1), r[:, 2], rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(c[:, 2] - c[:, 1], axis=1), r[:, 3], rtol=1e-9)
    np.testing.assert_allclose(np.degrees(np.arctan2(e12[:, 1], e12[:, 0])), r[:, 4], atol=1e-9)
    # Corners -> rect -> corners: the same rectangle (as a set of points) for any edge direction.
    flipped = c[:, [2, 3, 0, 1]]  # p1->p2 pointing the other way
    back = grasps.rect_to_corners(grasps.corners_to_rect(flipped))
    for i in range(len(r)):
        a = np.sort(np.round(back[i], 6), axis=0)
        b = np.sort(np.round(flipped[i], 6), axis=0)
        np.testing.assert_allclose(a, b, atol=1e-5)
    # Flat 8-vector form is accepted.
    np.testing.assert_allclose(grasps.corners_to_rect(c.reshape(-1, 8)), r, atol=1e-9)


def test_eq1_encode_decode_formula_and_round_trip():
    rng = np.random.default_rng(1)
    g = _random_rects(rng, 200)
    a = _random_rects(rng, 200)
    k, std = 4, 0.4
    d = grasps.encode(g, a, k, std)
    # Direct transcription of Eq. 1 (inverted) with the angle difference wrapped to (-90, 90].
    dt = (g[:, 4] - a[:, 4] + 90.0) % 180.0 - 90.0
    dt = np.where(dt <= -90, dt + 180, dt)
    want = np.stack([(g[:, 0] - a[:, 0]) / a[:, 2], (g[:, 1] - a[:, 1]) / a[:, 3],
                     np.log(g[:, 2] / a[:, 2]), np.log(g[:, 3] / a[:, 3]), dt / (90.0 / k)], 1)
    np.testing.assert_allclose(d, want / std, rtol=1e-9, atol=1e-9)
    back = grasps.decode(d, a, k, std)
    np.testing.assert_allclose(back[:, :4], g[:, :4], rtol=1e-9)
    np.testing.assert_allclose(grasps.angle_difference(back[:, 4], g[:, 4]), 0, atol=1e-9)
    # The forward formula of Eq. 1 on hand-made numbers.
    anchor = np.array([10.0, 20.0, 12.0, 12.0, 22.5])
    out = grasps.decode(np.array([0.5, -1.0, np.log(2.0), 0.0, 1.0]), anchor, 4, std=1.0)
    np.testing.assert_allclose(out, [16.0, 8.0, 24.0, 12.0, 45.0], atol=1e-12)


def test_eq1_in_jax_matches_numpy():
    rng = np.random.default_rng(2)
    g = _random_rects(rng, 64).astype(np.float32)
    a = _random_rects(rng, 64).astype(np.float32)
    dj = jax.jit(lambda g, a: grasps.encode(g, a, 4, 0.4, xp=jnp))(g, a)
    np.testing.assert_allclose(np.asarray(dj), grasps.encode(g.astype(float), a.astype(float),
                                                             4, 0.4), rtol=1e-4, atol=2e-4)
