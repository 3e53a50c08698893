"""configs/vmrd_authors.py's test-time quirks: the class-major choice of one direction per pair
and the authors' grasp decoding, against hand-worked cases and NumPy transcriptions of their
test code (docs/architecture.md)."""

import jax.numpy as jnp
import numpy as np

from configs import get_config
from mtgrasp_jax.labels import CHILD, NONE, PARENT
from mtgrasp_jax.ops.anchors import default_grasp_angles
from mtgrasp_jax.perception.grasp import GraspAnchors, top_grasps
from mtgrasp_jax.reasoning.relation import class_major_directions


def test_class_major_directions_hand_worked():
    # Slots 0, 1, 2 with classes (3, 1, 1) and scores (0.9, 0.6, 0.8): class-major order is
    # slot 2 (class 1, 0.8), slot 1 (class 1, 0.6), slot 0 (class 3). So each pair keeps the
    # direction from its earlier slot in that order: (2, 1), (2, 0), (1, 0); the reverse is the
    # mirror (PARENT <-> CHILD).
    rng = np.random.default_rng(0)
    p = rng.dirichlet(np.ones(3), size=(1, 3, 3)).astype(np.float32)
    out = np.asarray(class_major_directions(jnp.asarray(p), jnp.array([[3, 1, 1]]),
                                            jnp.array([[0.9, 0.6, 0.8]])))

    def mirror(v):
        return v[[CHILD, PARENT, NONE]]

    for first, second in ((2, 1), (2, 0), (1, 0)):
        np.testing.assert_array_equal(out[0, first, second], p[0, first, second])
        np.testing.assert_array_equal(out[0, second, first], mirror(p[0, first, second]))


def test_authors_grasp_decode_matches_their_formula_in_their_angle_sign():
    # Their decode (test_net.py): d = raw * 0.4 + 0.4; x = d_x wa + xa, w = exp(d_w) wa,
    # theta = d_theta 22.5 + theta_a, no bound, no wrap; angles counter-clockwise on screen.
    # An imported checkpoint has anchor a -> k - 1 - a and d_theta negated, so in the project's
    # sign the grasp is theirs with theta -> -theta.
    rng = np.random.default_rng(1)
    g, k, size, std = 2, 4, 12.0, 0.4
    rois = np.array([[[10.0, 20.0, 60.0, 90.0]]], np.float32)
    raw = rng.normal(0, 2, (1, 1, g * g * k, 5)).astype(np.float32)   # theirs, anchor order a
    logits = rng.normal(size=(1, 1, g * g * k, 2)).astype(np.float32)
    ours = raw.reshape(g * g, k, 5)[:, ::-1].copy()
    ours[..., 4] *= -1
    ours_logits = logits.reshape(g * g, k, 2)[:, ::-1]
    grasps, scores = top_grasps(jnp.asarray(ours.reshape(1, 1, -1, 5)),
                                jnp.asarray(ours_logits.reshape(1, 1, -1, 2)), jnp.asarray(rois),
                                GraspAnchors(g, k, size, std), top_n=g * g * k,
                                decode="authors")
    theirs_angles = -default_grasp_angles(k)[::-1]      # their anchor a's angle, their sign
    want = []
    for cell in range(g * g):
        iy, ix = divmod(cell, g)
        xa = 10.0 + (ix + 0.5) * 50.0 / g
        ya = 20.0 + (iy + 0.5) * 70.0 / g
        for a in range(k):
            d = raw[0, 0, cell * k + a] * std + std
            want.append([d[0] * size + xa, d[1] * size + ya, np.exp(d[2]) * size,
                         np.exp(d[3]) * size, -(d[4] * 90.0 / k + theirs_angles[a])])
    want = np.array(want)
    got = {tuple(np.round(x, 3)) for x in np.asarray(grasps)[0, 0]}
    assert got == {tuple(np.round(x, 3)) for x in want}
    plain, _ = top_grasps(jnp.asarray(ours.reshape(1, 1, -1, 5)),
                          jnp.asarray(ours_logits.reshape(1, 1, -1, 2)), jnp.asarray(rois),
                          GraspAnchors(g, k, size, std), top_n=1)
    assert not np.allclose(np.asarray(plain)[0, 0, 0], np.asarray(grasps)[0, 0, 0])


def test_vmrd_authors_config_differs_from_vmrd_only_in_the_quirks():
    """Test-time quirks, and where the paper's text and their training code disagree."""
    a, b = get_config("vmrd_authors").to_dict(), get_config("vmrd").to_dict()
    assert a["model"]["test"].pop("relation_directions") == "class_major"
    assert a["model"]["grasp"].pop("decode") == "authors"
    del b["model"]["test"]["relation_directions"], b["model"]["grasp"]["decode"]
    theirs = {("train", "lr_schedule"): "multistep", ("train", "lr_boundaries"): (200001, 400002),
              ("train", "num_steps"): 507960, ("data", "short_side"): 800,
              ("data", "max_size"): 8192, ("data", "canvas"): (800, 1067),
              ("data", "relation_labels"): "one_sided"}
    for (section, key), value in theirs.items():
        assert a[section].pop(key) == value, key
        del b[section][key]
    for k in ("crop", "expand_prob", "expand_max", "expand_fill", "contrast", "contrast_about",
              "saturation", "gray_prob", "channel_swap_prob", "clip_pixels"):  # augmentation
        a["data"].pop(k), b["data"].pop(k)
    assert a == b
