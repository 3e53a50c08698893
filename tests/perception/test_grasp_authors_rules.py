"""The authors' grasp target and loss rules (``model.grasp.clamp_centres``, ``mining``,
``reg_norm``; on in configs/vmrd.py) against NumPy transcriptions of their code
(../shared/authors/training_facts.md, "Their grasp targets and loss"), on random RoIs, grasps
with centres inside and outside their RoI, and random logits. Each test also checks that the
project's rule (the switch off) gives another answer, so it fails if the rule is off."""

import importlib.util
import pathlib

import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.geometry import grasps as grasp_ops
from mtgrasp_jax.model.options import check_model_config
from mtgrasp_jax.ops import anchors as anchor_ops
from mtgrasp_jax.perception import grasp

ROOT = pathlib.Path(__file__).resolve().parents[2]
SPEC = grasp.GraspAnchors()          # 7 x 7 cells, k = 4, 12 px, std 0.4
K = SPEC.grid * SPEC.grid * SPEC.k   # 196 anchors per RoI


def _random_scene(seed, b=2, f=6, n_g=40, n_obj=3):
    """RoIs (B, F, 4), their matched object and fg flag, and GT grasps whose centres fall in
    [x1 - w/2, x2 + w/2]: about half of them outside the RoI of their owner."""
    rng = np.random.default_rng(seed)
    x1 = rng.uniform(0, 200, (b, f))
    y1 = rng.uniform(0, 200, (b, f))
    rois = np.stack([x1, y1, x1 + rng.uniform(20, 150, (b, f)),
                     y1 + rng.uniform(20, 150, (b, f))], -1).astype(np.float32)
    matched = rng.integers(0, n_obj, (b, f)).astype(np.int32)
    is_fg = rng.random((b, f)) < 0.8
    owner = rng.integers(0, n_obj, (b, n_g)).astype(np.int32)
    valid = rng.random((b, n_g)) < 0.9
    # each grasp near one RoI of its image (its owner's object, mostly)
    near = rng.integers(0, f, (b, n_g))
    r = np.take_along_axis(rois, near[..., None], 1)
    w, h = r[..., 2] - r[..., 0], r[..., 3] - r[..., 1]
    cx = r[..., 0] + rng.uniform(-0.5, 1.5, (b, n_g)) * w
    cy = r[..., 1] + rng.uniform(-0.5, 1.5, (b, n_g)) * h
    owner = np.where(rng.random((b, n_g)) < 0.8, np.take_along_axis(matched, near, 1), owner)
    g = np.stack([cx, cy, rng.uniform(5, 40, (b, n_g)), rng.uniform(5, 20, (b, n_g)),
                  rng.uniform(-90, 90, (b, n_g))], -1).astype(np.float32)
    return rois, matched, is_fg, g, owner, valid


def _np_match_clamped(rois, matched, is_fg, g, owner, valid, spec=SPEC):
    """The authors' matching, loop by loop: the owner's grasps of a fg RoI, the centre made
    RoI-relative and clamped to [0, w] x [0, h], then the anchor of the cell holding it (the
    border x = w / y = h in the last cell, the rule without their float32 rounding) at each
    angle within 90 / k. Returns the match (B, F, K, G) and the clamped centres (B, F, G, 2)."""
    grid, k = spec.grid, spec.k
    angles = np.asarray(spec.angle_values(), np.float32)
    b, f = rois.shape[:2]
    n_g = g.shape[1]
    match = np.zeros((b, f, K, n_g), bool)
    cent = np.zeros((b, f, n_g, 2), np.float32)
    for bi in range(b):
        for fi in range(f):
            x1, y1, x2, y2 = rois[bi, fi]
            w, h = x2 - x1, y2 - y1
            cw, ch = np.float32(w / grid), np.float32(h / grid)
            for gi in range(n_g):
                xr = min(max(g[bi, gi, 0] - x1, 0.0), w)
                yr = min(max(g[bi, gi, 1] - y1, 0.0), h)
                cent[bi, fi, gi] = (x1 + xr, y1 + yr)
                if not (is_fg[bi, fi] and valid[bi, gi] and owner[bi, gi] == matched[bi, fi]):
                    continue
                ix = min(int(np.floor((cent[bi, fi, gi, 0] - x1) / cw)), grid - 1)
                iy = min(int(np.floor((cent[bi, fi, gi, 1] - y1) / ch)), grid - 1)
                for a in range(k):
                    d = (g[bi, gi, 4] - angles[a] + 90.0) % 180.0 - 90.0
                    if abs(d) <= 90.0 / k:
                        match[bi, fi, (iy * grid + ix) * k + a, gi] = True
    return match, cent


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clamped_match_vs_numpy(seed):
    rois, matched, is_fg, g, owner, valid = _random_scene(seed)
    ref, _ = _np_match_clamped(rois, matched, is_fg, g, owner, valid)
    got = np.asarray(grasp.grasp_match(rois, matched, is_fg, g, owner, valid, SPEC,
                                       clamp_centres=True))
    np.testing.assert_array_equal(got, ref)
    # the scene has matched centres outside their RoI, on all four sides
    x, y = g[:, None, :, 0], g[:, None, :, 1]
    hit = ref.any(2)
    for outside in (x < rois[..., 0:1], x > rois[..., 2:3], y < rois[..., 1:2],
                    y > rois[..., 3:4]):
        assert (hit & outside).any()
    # off (the project's rule), those match nothing: another answer
    off = np.asarray(grasp.grasp_match(rois, matched, is_fg, g, owner, valid, SPEC))
    assert off.sum() < got.sum()
    assert not (off & ~got).any()


@pytest.mark.parametrize("seed", [3, 4])
def test_clamped_targets_vs_numpy(seed):
    """A positive anchor's target: the mean of its matched grasps' Eq. 1 deltas, each grasp
    with its centre clamped onto the RoI."""
    rois, matched, is_fg, g, owner, valid = _random_scene(seed)
    ref_match, cent = _np_match_clamped(rois, matched, is_fg, g, owner, valid)
    anchors = anchor_ops.grasp_anchors(rois, SPEC.grid, SPEC.k, SPEC.size)  # (B, F, K, 5)
    b, f = rois.shape[:2]
    ref = np.zeros((b, f, K, 5), np.float32)
    for bi, fi, ki in np.argwhere(ref_match.any(-1)):
        gi = np.flatnonzero(ref_match[bi, fi, ki])
        gc = g[bi, gi].copy()
        gc[:, :2] = cent[bi, fi, gi]
        enc = grasp_ops.encode(gc, np.broadcast_to(anchors[bi, fi, ki], gc.shape), SPEC.k,
                               SPEC.std)
        ref[bi, fi, ki] = enc.mean(0)
    t = grasp.grasp_targets(rois, matched, is_fg, g, owner, valid, SPEC, clamp_centres=True)
    np.testing.assert_array_equal(np.asarray(t["positive"]), ref_match.any(-1))
    np.testing.assert_array_equal(np.asarray(t["num_matches"]), ref_match.sum(-1))
    np.testing.assert_allclose(np.asarray(t["deltas"]), ref, rtol=2e-4, atol=2e-4)
    off = grasp.grasp_targets(rois, matched, is_fg, g, owner, valid, SPEC)
    assert np.asarray(off["positive"]).sum() < ref_match.any(-1).sum()


def _np_ce(logits, label):
    m = logits.max(-1, keepdims=True)
    lse = (m + np.log(np.exp(logits - m).sum(-1, keepdims=True)))[..., 0]
    return lse - logits[..., label]


def _np_authors_loss(logits, deltas, pos, target, fg, ratio=3, pos_weight=2.0):
    """Their _mine_hard_samples and _smooth_l1_loss on the fg RoIs (one row each): per row
    ``min(ratio P_r, K - 1)`` negatives by not-graspable CE, positives excluded (set to -1);
    one CE mean over the kept anchors; outside weights ``(2 pos + neg) / ((P_r + N_r) | 1)``,
    inside weights ``pos``, smooth-L1 sigma 1 summed per row, mean over the rows."""
    lg, d, p, t = logits[fg], deltas[fg], pos[fg], target[fg]   # (R, K, ...)
    n_r = p.sum(-1)
    num_neg = np.minimum(ratio * n_r, p.shape[-1] - 1)
    loss_c = _np_ce(lg, 0).astype(np.float64)
    loss_c[p] = -1.0
    neg = np.zeros_like(p)
    for r in range(len(p)):
        order = np.argsort(-loss_c[r], kind="stable")
        neg[r, order[:num_neg[r]]] = True
    assert not (neg & p).any()
    kept_ce = np.concatenate([_np_ce(lg, 1)[p], _np_ce(lg, 0)[neg]])
    cls = kept_ce.mean() if kept_ce.size else 0.0
    iw = p[..., None].astype(np.float64)
    ow = ((pos_weight * p + neg) / ((n_r + num_neg) | 1)[:, None])[..., None]
    diff = iw * (d - t)
    a = np.abs(diff)
    sl1 = np.where(a < 1.0, 0.5 * diff ** 2, a - 0.5)
    reg = (ow * sl1).sum((2, 1)).mean() if len(p) else 0.0
    return cls, reg, neg


def _random_loss_inputs(seed, b=2, f=8):
    rng = np.random.default_rng(seed)
    logits = rng.normal(0, 2, (b, f, K, 2)).astype(np.float32)
    deltas = rng.normal(0, 1.5, (b, f, K, 5)).astype(np.float32)
    target = rng.normal(0, 1.5, (b, f, K, 5)).astype(np.float32)
    # 0 to 49 positives per RoI (more stops their training: their negatives then overlap)
    n_r = np.where(rng.random((b, f)) < 0.2, 0, rng.integers(1, K // 4 + 1, (b, f)))
    pos = rng.random((b, f, K)).argsort(-1).argsort(-1) < n_r[..., None]
    fg = rng.random((b, f)) < 0.75
    fg[0, 0] = True
    pos[0, 0] = False        # a fg RoI without positives (counts as 0 in the regression mean)
    fg[1, 0], pos[1, 0, :5] = True, True
    return logits, deltas, pos, target, fg


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_per_roi_mining_vs_numpy(seed):
    logits, deltas, pos, target, fg = _random_loss_inputs(seed)
    ref_cls, _, ref_neg = _np_authors_loss(logits, deltas, pos, target, fg)
    ce0 = jnp.asarray(_np_ce(logits, 0))
    cand = fg[..., None] & ~pos
    keep = np.minimum(3 * pos.sum(-1), K - 1)
    mask = np.asarray(grasp.hard_negative_mask_rows(ce0, cand, keep))
    np.testing.assert_array_equal(mask[fg], ref_neg)
    assert not mask[~fg].any()
    cls, _ = grasp.grasp_loss(logits, deltas, pos, target, fg, mining="per_roi")
    np.testing.assert_allclose(float(cls), ref_cls, rtol=1e-5)
    # the batch-wide mining picks other negatives and gives another loss
    cls_off, _ = grasp.grasp_loss(logits, deltas, pos, target, fg)
    assert abs(float(cls_off) - ref_cls) > 1e-3 * ref_cls


@pytest.mark.parametrize("seed", [4, 5, 6, 7])
def test_per_roi_reg_norm_vs_numpy(seed):
    logits, deltas, pos, target, fg = _random_loss_inputs(seed)
    _, ref_reg, _ = _np_authors_loss(logits, deltas, pos, target, fg)
    for mining in ("per_roi", "batch"):   # the normalisation does not depend on the mining
        _, reg = grasp.grasp_loss(logits, deltas, pos, target, fg, mining=mining,
                                  reg_norm="per_roi")
        np.testing.assert_allclose(float(reg), ref_reg, rtol=1e-5)
    # at P_r <= 49 the denominator is 4 P_r + 1 (the formula)
    p = pos[fg]
    diff = deltas[fg] - target[fg]
    a = np.abs(diff)
    sl1 = np.where(a < 1.0, 0.5 * diff ** 2, a - 0.5).sum(-1)
    formula = (2.0 * np.where(p, sl1, 0.0).sum(-1) / (4 * p.sum(-1) + 1)).mean()
    np.testing.assert_allclose(ref_reg, formula, rtol=1e-6)
    _, reg_off = grasp.grasp_loss(logits, deltas, pos, target, fg, mining="per_roi")
    assert abs(float(reg_off) - ref_reg) > 1e-2 * ref_reg


def test_authors_loss_empty_and_finite():
    logits, deltas, pos, target, fg = _random_loss_inputs(0)
    none = np.zeros_like(pos)
    for fg_ in (fg, np.zeros_like(fg)):
        cls, reg = grasp.grasp_loss(logits, deltas, none, target, fg_, mining="per_roi",
                                    reg_norm="per_roi")
        assert float(cls) == 0.0 and float(reg) == 0.0


def _load_config(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "configs" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config()


def test_configs_and_branch():
    vmrd, synthetic = _load_config("vmrd"), _load_config("synthetic")
    for cfg, on in ((vmrd, True), (synthetic, False)):
        check_model_config(cfg.model)
        br = grasp.GraspBranch.from_config(cfg.model, num_foreground=4)
        assert br.clamp_centres is on
        assert br.mining == ("per_roi" if on else "batch")
        assert br.reg_norm == ("per_roi" if on else "batch")
    for field in ("mining", "reg_norm"):
        bad = _load_config("vmrd")
        bad.model.grasp[field] = "per_image"
        with pytest.raises(ValueError, match=f"model.grasp.{field}"):
            check_model_config(bad.model)
