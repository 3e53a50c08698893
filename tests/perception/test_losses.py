"""The perception heads' losses (``perception/rpn.py``, ``detection.py``, ``grasp.py``) against
NumPy, the grasp head's hard negatives, and every head's loss (the relation head's too) finite
with no positives or only padding. The relation loss against NumPy:
tests/reasoning/test_relation.py."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.ops.loss_terms import smooth_l1
from mtgrasp_jax.perception import detection, grasp, rpn
from mtgrasp_jax.reasoning import relation


def _np_smooth_l1(x, beta):
    ax = np.abs(x)
    return np.where(ax < beta, 0.5 * x * x / beta, ax - 0.5 * beta) if beta > 0 else ax


def _np_log_softmax(x):
    x = x - x.max(-1, keepdims=True)
    return x - np.log(np.exp(x).sum(-1, keepdims=True))


def _np_ce(logits, labels):
    return -np.take_along_axis(_np_log_softmax(logits), labels[..., None], -1)[..., 0]


@pytest.mark.parametrize("beta", [1.0, 1.0 / 9.0, 0.0])
def test_smooth_l1(beta):
    x = np.linspace(-3, 3, 61).astype(np.float32)
    np.testing.assert_allclose(smooth_l1(jnp.asarray(x), beta), _np_smooth_l1(x, beta),
                               rtol=1e-6, atol=1e-7)
    if beta > 0:  # continuous at |x| = beta with slope 1 beyond
        assert float(smooth_l1(jnp.float32(beta), beta)) == pytest.approx(0.5 * beta)


def test_rpn_loss_vs_numpy():
    rng = np.random.default_rng(0)
    b, a = 2, 50
    labels = rng.integers(-1, 2, (b, a)).astype(np.int32)
    logits = rng.normal(size=(b, a)).astype(np.float32)
    pred = rng.normal(size=(b, a, 4)).astype(np.float32)
    tgt = rng.normal(size=(b, a, 4)).astype(np.float32) * (labels == 1)[..., None]
    cls, box = jax.jit(rpn.rpn_loss)(logits, pred, dict(labels=labels, deltas=tgt))
    s = labels >= 0
    y = (labels == 1).astype(np.float64)
    p = 1 / (1 + np.exp(-logits.astype(np.float64)))
    ce = -(y * np.log(p) + (1 - y) * np.log(1 - p))
    np.testing.assert_allclose(cls, ce[s].mean(), rtol=1e-5)
    reg = _np_smooth_l1(pred - tgt, 1 / 9).sum(-1)
    np.testing.assert_allclose(box, reg[labels == 1].sum() / s.sum(), rtol=1e-5)


def test_rcnn_loss_vs_numpy():
    rng = np.random.default_rng(1)
    b, r, c = 2, 16, 5
    logits = rng.normal(size=(b, r, c)).astype(np.float32)
    pred = rng.normal(size=(b, r, c, 4)).astype(np.float32)
    valid = rng.uniform(size=(b, r)) < 0.8
    fg = valid & (rng.uniform(size=(b, r)) < 0.4)
    labels = np.where(fg, rng.integers(1, c, (b, r)), 0).astype(np.int32)
    tgt = rng.normal(size=(b, r, 4)).astype(np.float32) * fg[..., None]
    t = dict(labels=labels, box_targets=tgt, roi_valid=valid, is_fg=fg)
    cls, box = jax.jit(detection.rcnn_loss)(logits, pred, t)
    ce = _np_ce(logits.astype(np.float64), labels)
    np.testing.assert_allclose(cls, ce[valid].mean(), rtol=1e-5)
    tot = 0.0
    for i in range(b):
        for j in range(r):
            if fg[i, j]:
                tot += _np_smooth_l1(pred[i, j, labels[i, j]] - tgt[i, j], 1.0).sum()
    np.testing.assert_allclose(box, tot / valid.sum(), rtol=1e-5)


def test_hard_negative_mask_hand_made():
    loss = jnp.array([0.1, 5.0, 0.3, 2.0, 9.0, 4.0, 0.2, 2.0])
    cand = jnp.array([1, 1, 1, 1, 0, 1, 1, 1], bool)  # 9.0 is a positive: not a candidate
    np.testing.assert_array_equal(np.flatnonzero(grasp.hard_negative_mask(loss, cand, 3)),
                                  [1, 3, 5])  # 5, 4 and the first of the tied 2.0
    np.testing.assert_array_equal(np.flatnonzero(grasp.hard_negative_mask(loss, cand, 0)), [])
    assert grasp.hard_negative_mask(loss, cand, 100).sum() == 7


def _np_grasp_loss(logits, deltas, pos, tgt, roi_fg, ratio=3):
    pos = pos & roi_fg[..., None]
    cand = roi_fg[..., None] & ~pos
    ce1 = _np_ce(logits.astype(np.float64), np.ones(pos.shape, int))
    ce0 = _np_ce(logits.astype(np.float64), np.zeros(pos.shape, int))
    p = pos.sum()
    neg_losses = np.sort(ce0[cand])[::-1][:ratio * p]
    cls = (ce1[pos].sum() + neg_losses.sum()) / max(p + len(neg_losses), 1)
    reg = _np_smooth_l1(deltas - tgt, 1.0).sum(-1)[pos].sum() / max(p, 1)
    return cls, reg


def test_grasp_loss_vs_numpy():
    rng = np.random.default_rng(2)
    b, f, k = 2, 3, 20
    logits = rng.normal(size=(b, f, k, 2)).astype(np.float32)
    deltas = rng.normal(size=(b, f, k, 5)).astype(np.float32)
    tgt = rng.normal(size=(b, f, k, 5)).astype(np.float32)
    pos = rng.uniform(size=(b, f, k)) < 0.1
    roi_fg = np.array([[True, True, False], [True, False, True]])
    cls, reg = jax.jit(grasp.grasp_loss)(logits, deltas, pos, tgt, roi_fg)
    ref_cls, ref_reg = _np_grasp_loss(logits, deltas, pos, tgt, roi_fg)
    np.testing.assert_allclose(cls, ref_cls, rtol=1e-5)
    np.testing.assert_allclose(reg, ref_reg, rtol=1e-5)
    # many positives: fewer candidates than 3P -> every candidate is used
    pos2 = rng.uniform(size=(b, f, k)) < 0.6
    cls2, _ = jax.jit(grasp.grasp_loss)(logits, deltas, pos2, tgt, roi_fg)
    np.testing.assert_allclose(cls2, _np_grasp_loss(logits, deltas, pos2, tgt, roi_fg)[0],
                               rtol=1e-5)


def test_grasp_loss_picks_exactly_the_3p_hardest():
    # one foreground RoI with 8 anchors; anchor 0 positive; the not-graspable cross-entropy of
    # a negative is softplus(l1 - l0), so the graspable logit l1 orders the negatives
    l1 = np.array([0.0, 3.0, -1.0, 2.0, 0.5, -2.0, 1.0, -3.0], np.float32)
    logits = np.stack([np.zeros(8, np.float32), l1], -1)[None, None]
    pos = np.zeros((1, 1, 8), bool)
    pos[0, 0, 0] = True
    z = np.zeros((1, 1, 8, 5), np.float32)
    cls, reg = jax.jit(grasp.grasp_loss)(logits, z, pos, z, np.ones((1, 1), bool))
    sp = np.log1p(np.exp(-l1.astype(np.float64)))  # -log p(graspable)
    sn = np.log1p(np.exp(l1.astype(np.float64)))  # -log p(not graspable)
    hardest = [1, 3, 6]  # l1 = 3, 2, 1
    np.testing.assert_allclose(cls, (sp[0] + sn[hardest].sum()) / 4, rtol=1e-6)
    assert float(reg) == 0.0


def test_zero_positives_and_all_padding_are_finite():
    b, f, k, a, r, c, d = 2, 3, 8, 12, 6, 4, 5
    logits = jnp.asarray(np.random.default_rng(3).normal(size=(b, f, k, 2)), jnp.float32)
    z5 = jnp.zeros((b, f, k, 5))
    no_pos = jnp.zeros((b, f, k), bool)
    rpn_t = dict(labels=-jnp.ones((b, a), jnp.int32), deltas=jnp.zeros((b, a, 4)))
    roi_t = dict(labels=jnp.zeros((b, r), jnp.int32), box_targets=jnp.zeros((b, r, 4)),
                 roi_valid=jnp.zeros((b, r), bool), is_fg=jnp.zeros((b, r), bool))
    rel_lab = jnp.zeros((b, d, d), jnp.int32)
    rel_ok = jnp.zeros((b, d, d), bool)

    def all_losses(params):
        g_lg, g_d, rpn1, rpn_d, rc, rc_d, rel = params
        return jnp.stack([
            # P = 0 with foreground RoIs (no negatives either), then all padding
            *grasp.grasp_loss(g_lg, g_d, no_pos, z5, jnp.ones((b, f), bool)),
            *grasp.grasp_loss(g_lg, g_d, no_pos, z5, jnp.zeros((b, f), bool)),
            *rpn.rpn_loss(rpn1, rpn_d, rpn_t),
            *detection.rcnn_loss(rc, rc_d, roi_t),
            relation.relation_loss(rel, rel_lab, rel_ok),
        ])

    params = (logits, z5, jnp.zeros((b, a)), jnp.zeros((b, a, 4)),
              jnp.zeros((b, r, c)), jnp.zeros((b, r, c, 4)), jnp.zeros((b, d, d, 3)))
    vals = jax.jit(all_losses)(params)
    np.testing.assert_array_equal(np.asarray(vals), 0.0)
    grads = jax.jit(jax.grad(lambda p: all_losses(p).sum()))(params)
    for g in jax.tree.leaves(grads):
        assert np.isfinite(np.asarray(g)).all()


def test_grasp_loss_gradient_equals_fixed_selection():
    # the gradient is that of the loss with the chosen hard negatives held fixed
    rng = np.random.default_rng(5)
    logits = rng.normal(size=(1, 2, 10, 2)).astype(np.float32)
    pos = rng.uniform(size=(1, 2, 10)) < 0.2
    pos[0, 0, 0] = True
    z = jnp.zeros((1, 2, 10, 5))
    fg = np.ones((1, 2), bool)
    ce0 = _np_ce(logits.astype(np.float64), np.zeros(pos.shape, int))
    p = pos.sum()
    sel = np.zeros(pos.size, bool)
    sel[np.argsort(-np.where(pos, -np.inf, ce0).reshape(-1))[:3 * p]] = True
    sel = sel.reshape(pos.shape) & ~pos

    def fixed(x):
        logp = jax.nn.log_softmax(x, -1)
        return -(jnp.sum(jnp.where(pos, logp[..., 1], 0)) + jnp.sum(jnp.where(sel, logp[..., 0],
                                                                           0))) / (p + sel.sum())

    g = jax.jit(jax.grad(lambda x: grasp.grasp_loss(x, z, pos, z, fg)[0]))(logits)
    np.testing.assert_allclose(g, jax.jit(jax.grad(fixed))(logits), rtol=1e-5, atol=1e-7)
