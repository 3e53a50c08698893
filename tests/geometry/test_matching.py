"""The three detection matchers (``geometry/matching.py``) against plain-loop NumPy transcriptions
of their rules on random inputs (ties, padding, other classes, batches), in NumPy and in
jitted JAX, and on hand-made cases."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.geometry.matching import (
    best_iou_match,
    greedy_one_to_one_match,
    max_iou_any_class_match,
)


def _best_loop(iou, dc, gc, dv, gv, thr):
    """Many-to-one: each valid detection, its best valid same-class GT (first of ties) at IoU
    >= thr and > 0."""
    d, m = iou.shape
    slot, ok = np.zeros(d, np.int64), np.zeros(d, bool)
    for i in range(d):
        best, arg = 0.0, 0
        for j in range(m):
            v = iou[i, j] if (dc[i] == gc[j] and gv[j]) else 0.0
            if v > best:
                best, arg = v, j
        slot[i] = arg
        ok[i] = bool(dv[i]) and best >= thr and best > 0
    return slot, ok


def _any_class_loop(iou, dv, gv):
    """Many-to-one, any class, no threshold: each valid detection, its highest-IoU valid GT
    (first of ties, IoU 0 included), when the image has a valid GT."""
    d, m = iou.shape
    slot, ok = np.zeros(d, np.int64), np.zeros(d, bool)
    for i in range(d):
        best, arg = -1.0, -1
        for j in range(m):
            if gv[j] and iou[i, j] > best:
                best, arg = iou[i, j], j
        if dv[i] and arg >= 0:
            slot[i], ok[i] = arg, True
    return slot, ok


def _greedy_loop(iou, dc, gc, dv, gv, thr, ties):
    """Greedy one-to-one in detection order: the free valid same-class GT with the highest IoU
    (first or last of ties), when above thr."""
    d, m = iou.shape
    taken = [False] * m
    out = [-1] * d
    for i in range(d):
        if not dv[i]:
            continue
        cand = [j for j in range(m) if gv[j] and dc[i] == gc[j] and not taken[j]]
        if not cand:
            continue
        top = max(iou[i, j] for j in cand)
        j = [j for j in cand if iou[i, j] == top][-1 if ties == "last" else 0]
        if top > thr:
            out[i], taken[j] = j, True
    return np.array(out)


def _random_case(rng, b, d, m):
    # IoUs on a coarse grid, so that ties (and values exactly at the threshold) are common
    iou = rng.integers(0, 11, (b, d, m)) / 10.0
    dc = rng.integers(1, 4, (b, d))
    gc = rng.integers(1, 4, (b, m))
    dv = rng.uniform(size=(b, d)) < 0.85
    gv = rng.uniform(size=(b, m)) < 0.8
    return iou, dc, gc, dv, gv


@pytest.mark.parametrize("thr", [0.5, 0.3])
def test_best_iou_match_equals_the_loop(thr):
    rng = np.random.default_rng(0)
    iou, dc, gc, dv, gv = _random_case(rng, 30, 6, 5)
    iou = np.where(gv[:, None, :] & dv[:, :, None], iou, 0.0)   # as pairwise_iou pads them
    jitted = jax.jit(functools.partial(best_iou_match, iou_threshold=thr, xp=jnp))
    slot_j, ok_j = map(np.asarray, jitted(jnp.asarray(iou, jnp.float32), dc, gc, dv, gv))
    slot_n, ok_n = best_iou_match(iou, dc, gc, dv, gv, thr)
    assert slot_j.dtype == np.int32 and ok_j.dtype == bool
    for n in range(len(iou)):
        slot, ok = _best_loop(iou[n], dc[n], gc[n], dv[n], gv[n], thr)
        for got_slot, got_ok in ((slot_j[n], ok_j[n]), (slot_n[n], ok_n[n])):
            np.testing.assert_array_equal(got_ok, ok, err_msg=f"image {n}")
            np.testing.assert_array_equal(got_slot[ok], slot[ok], err_msg=f"image {n}")
    assert 0 < ok_n.sum() < dv.sum()
    # several detections take the same GT
    assert any(len(set(slot_n[n][ok_n[n]])) < ok_n[n].sum() for n in range(len(iou)))


def test_max_iou_any_class_match_equals_the_loop():
    rng = np.random.default_rng(2)
    iou, dc, gc, dv, gv = _random_case(rng, 40, 6, 5)
    iou = np.where(gv[:, None, :] & dv[:, :, None], iou, 0.0)   # as pairwise_iou pads them
    iou[:, 0] = 0.0                       # a detection overlapping nothing
    gv[0] = False                         # an image without ground truth
    jitted = jax.jit(functools.partial(max_iou_any_class_match, xp=jnp))
    slot_j, ok_j = map(np.asarray, jitted(jnp.asarray(iou, jnp.float32), dv, gv))
    slot_n, ok_n = max_iou_any_class_match(iou, dv, gv)
    assert slot_j.dtype == np.int32 and ok_j.dtype == bool and slot_n.shape == (40, 6)
    for n in range(len(iou)):
        slot, ok = _any_class_loop(iou[n], dv[n], gv[n])
        for got_slot, got_ok in ((slot_j[n], ok_j[n]), (slot_n[n], ok_n[n])):
            np.testing.assert_array_equal(got_ok, ok, err_msg=f"image {n}")
            np.testing.assert_array_equal(got_slot[ok], slot[ok], err_msg=f"image {n}")
    assert not ok_n[0].any() and np.array_equal(ok_n[1:], dv[1:] & gv[1:].any(-1)[:, None])
    # the rule differs from the same-class one: other classes and IoUs below 0.5 match too
    _, ok_same = best_iou_match(iou, dc, gc, dv, gv, 0.5)
    assert ok_n.sum() > ok_same.sum()
    mixed = (slot_n != best_iou_match(iou, dc, gc, dv, gv, 0.0)[0]) & ok_n
    assert mixed.any()


def test_max_iou_any_class_hand_made():
    # detection 0: ties at 0.6 -> the first valid GT (slot 0 is padding); detection 1 overlaps
    # nothing -> the first valid GT; detection 2 is padding
    iou = np.array([[0.9, 0.6, 0.6], [0.0, 0.0, 0.0], [0.0, 0.3, 0.0]])
    slot, ok = max_iou_any_class_match(iou, np.array([True, True, False]),
                                       np.array([False, True, True]))
    assert slot[:2].tolist() == [1, 1] and ok.tolist() == [True, True, False]
    slot, ok = max_iou_any_class_match(np.zeros((2, 0)))
    assert slot.shape == ok.shape == (2,) and not ok.any()


@pytest.mark.parametrize("ties", ["first", "last"])
def test_greedy_one_to_one_match_equals_the_loop(ties):
    rng = np.random.default_rng(1)
    iou, dc, gc, dv, gv = _random_case(rng, 30, 7, 5)
    jitted = jax.jit(functools.partial(greedy_one_to_one_match, ties=ties, xp=jnp))
    got_j = np.asarray(jitted(jnp.asarray(iou, jnp.float32), dc, gc, dv, gv))
    got_n = greedy_one_to_one_match(iou, dc, gc, dv, gv, ties=ties)
    assert got_j.dtype == got_n.dtype == np.int32 and got_n.shape == (30, 7)
    for n in range(len(iou)):
        want = _greedy_loop(iou[n], dc[n], gc[n], dv[n], gv[n], 0.5, ties)
        np.testing.assert_array_equal(got_j[n], want, err_msg=f"image {n}")
        np.testing.assert_array_equal(got_n[n], want, err_msg=f"image {n}")
        taken = want[want >= 0]
        assert len(set(taken)) == len(taken)   # one-to-one
    assert 30 < (got_n >= 0).sum() < dv.sum()


def test_greedy_ties_and_order_hand_made():
    # two GTs at the same IoU 0.8 for detection 0; detection 1 then takes the other one
    iou = np.array([[0.8, 0.8], [0.9, 0.7]])
    cls = np.ones(2, int)
    assert greedy_one_to_one_match(iou, cls, cls).tolist() == [0, 1]
    assert greedy_one_to_one_match(iou, cls, cls, ties="last").tolist() == [1, 0]
    # in the other order, detection 1 takes GT 0 first
    assert greedy_one_to_one_match(iou[::-1], cls, cls).tolist() == [0, 1]
    # the threshold is strict, another class never matches, a taken GT is not taken again
    assert greedy_one_to_one_match(np.array([[0.5], [0.6]]), [1, 1], [1]).tolist() == [-1, 0]
    assert greedy_one_to_one_match(np.array([[0.9]]), [2], [1]).tolist() == [-1]
    assert greedy_one_to_one_match(np.array([[0.9], [0.9]]), [1, 1], [1]).tolist() == [0, -1]
    # no GT, no detection; a batch axis of two
    assert greedy_one_to_one_match(np.zeros((3, 0)), [1, 1, 1], []).tolist() == [-1, -1, -1]
    assert greedy_one_to_one_match(np.zeros((2, 0, 4)), np.zeros((2, 0)),
                                   np.ones((2, 4))).shape == (2, 0)
    with pytest.raises(ValueError, match="ties"):
        greedy_one_to_one_match(iou, cls, cls, ties="random")


def test_best_iou_match_hand_made():
    iou = np.array([[0.5, 0.7], [0.49, 0.0], [0.6, 0.6], [0.9, 0.9]])
    slot, ok = best_iou_match(iou, [1, 1, 1, 2], [1, 1])
    assert slot.tolist()[:3] == [1, 0, 0] and ok.tolist() == [True, False, True, False]
    # at exactly the threshold it matches; an invalid GT or detection does not
    slot, ok = best_iou_match(np.array([[0.5, 0.8]]), [1], [1, 1], [True], [True, False])
    assert (slot.tolist(), ok.tolist()) == ([0], [True])
    assert best_iou_match(np.array([[0.8]]), [1], [1], [False])[1].tolist() == [False]
    slot, ok = best_iou_match(np.zeros((2, 0)), [1, 1], [])
    assert slot.shape == ok.shape == (2,) and not ok.any()
