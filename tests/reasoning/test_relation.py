"""The relation head's targets and loss (``reasoning/relation.py``): labels of GT pairs and of
detection pairs (online training), and the cross-entropy against NumPy. Its compile-once and
all-padding checks are with the other heads' (tests/perception/test_targets.py,
tests/perception/test_losses.py)."""

import functools

import jax
import numpy as np

from mtgrasp_jax import labels as L
from mtgrasp_jax.reasoning import relation


def _jit(fn, **kwargs):
    return jax.jit(functools.partial(fn, **kwargs))


def _np_ce(logits, labels):
    x = logits - logits.max(-1, keepdims=True)
    log_p = x - np.log(np.exp(x).sum(-1, keepdims=True))
    return -np.take_along_axis(log_p, labels[..., None], -1)[..., 0]


# ---------------------------------------------------------------------------------------------
# Targets


def _relation_scene():
    # object 1 lies on object 0, object 2 lies on object 1; slot 3 is padding
    rel = np.full((1, 4, 4), L.NONE, np.int32)
    rel[0, 0, 1], rel[0, 1, 0] = L.PARENT, L.CHILD
    rel[0, 1, 2], rel[0, 2, 1] = L.PARENT, L.CHILD
    gt = np.array([[[0, 0, 40, 40], [30, 30, 70, 70], [60, 60, 90, 90], [0, 0, 0, 0]]],
                  np.float32)
    cls = np.array([[1, 2, 3, 0]], np.int32)
    valid = np.array([[True, True, True, False]])
    return rel, gt, cls, valid


def test_relation_targets_gt_pairs():
    rel, _, _, valid = _relation_scene()
    lab, pv = map(np.asarray, _jit(relation.relation_targets)(rel, valid))
    ref_valid = np.zeros((4, 4), bool)
    ref_valid[:3, :3] = ~np.eye(3, dtype=bool)
    np.testing.assert_array_equal(pv[0], ref_valid)
    assert lab[0, 0, 1] == L.PARENT and lab[0, 1, 0] == L.CHILD
    assert lab[0, 1, 2] == L.PARENT and lab[0, 2, 1] == L.CHILD
    assert lab[0, 0, 2] == L.NONE and lab[0, 2, 0] == L.NONE
    assert (lab[0][~ref_valid] == L.NONE).all()


def test_relation_targets_for_detections():
    rel, gt, cls, valid = _relation_scene()
    det = np.array([[
        [31, 31, 70, 71],   # 0 -> GT1
        [0, 0, 41, 40],     # 1 -> GT0
        [29, 30, 70, 69],   # 2 -> GT1 as well (duplicate)
        [60, 60, 90, 90],   # 3: GT2's box but class 1 -> unmatched
        [60, 60, 90, 90],   # 4: GT2, padding
        [60, 60, 75, 75],   # 5: class 3, IoU 0.25 with GT2 -> unmatched
        [61, 60, 90, 90],   # 6 -> GT2
    ]], np.float32)
    dcls = np.array([[2, 1, 2, 1, 3, 3, 3]], np.int32)
    dvalid = np.array([[True, True, True, True, False, True, True]])
    lab, pv = map(np.asarray, _jit(relation.relation_targets_for_detections)(
        det, dcls, dvalid, gt, cls, valid, rel))
    expect = {  # (i, j) -> label; all other pairs invalid
        (0, 1): L.CHILD, (1, 0): L.PARENT, (2, 1): L.CHILD, (1, 2): L.PARENT,
        (0, 6): L.PARENT, (6, 0): L.CHILD, (2, 6): L.PARENT, (6, 2): L.CHILD,
        (1, 6): L.NONE, (6, 1): L.NONE,
    }
    got = {(int(i), int(j)): int(lab[0, i, j]) for i, j in zip(*np.nonzero(pv[0]), strict=True)}
    assert got == expect
    assert (lab[0][~pv[0]] == L.NONE).all()


# ---------------------------------------------------------------------------------------------
# Loss


def test_relation_loss_vs_numpy():
    rng = np.random.default_rng(4)
    b, d = 2, 5
    logits = rng.normal(size=(b, d, d, 3)).astype(np.float32)
    labels = rng.integers(0, 3, (b, d, d)).astype(np.int32)
    valid = rng.uniform(size=(b, d, d)) < 0.5
    out = jax.jit(relation.relation_loss)(logits, labels, valid)
    np.testing.assert_allclose(out, _np_ce(logits.astype(np.float64), labels)[valid].mean(),
                               rtol=1e-5)
