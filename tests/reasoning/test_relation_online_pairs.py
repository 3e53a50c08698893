"""The online relation pairs as the authors' code builds them (``configs/vmrd.py``):
``model.relation.online_source = "proposals"`` (the detections of a test-time-like detection on
the first ``online_proposals`` RPN proposals, not of the sampled RoIs) and
``model.relation.online_match = "max_iou_any_class"`` (each detection takes its highest-IoU
ground-truth object of any class, the first of ties, without a threshold; pairs of two
detections of the same object are left out). Against a plain-loop NumPy transcription on random
detections and ground truth, and in the online train forward of the tiny paper config."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_setup import tiny_paper_config

from configs import get_config
from mtgrasp_jax.data.sources import load_records
from mtgrasp_jax.labels import CHILD, NONE, PARENT
from mtgrasp_jax.model.network import MultiTaskNet, build_model
from mtgrasp_jax.perception.detection import ObjectBranch
from mtgrasp_jax.perception.rpn import RPN
from mtgrasp_jax.reasoning.relation import (
    OP2L,
    ordered_pairs,
    relation_targets_for_detections,
)
from mtgrasp_jax.training.loop import make_train_iterator
from mtgrasp_jax.training.step import init_state


def _iou(a, b):
    """IoU of two x1y1x2y2 boxes in continuous pixels (0 for an empty union)."""
    iw = max(min(a[2], b[2]) - max(a[0], b[0]), 0.0)
    ih = max(min(a[3], b[3]) - max(a[1], b[1]), 0.0)
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _authors_pairs(det_boxes, det_valid, gt_boxes, gt_valid, rel):
    """One image, the authors' rule as a loop: each valid detection's GT is the valid GT of any
    class with the highest IoU (the first of ties, 0 included); the ordered pair (i, k) of two
    matched detections takes the label of their GT pair unless both have the same GT.
    Returns labels (D, D), pair_valid (D, D), gt_of (D,) (-1: none) and the number of pairs
    left out for mapping to the same object."""
    d = len(det_boxes)
    gt_of = np.full(d, -1)
    for i in range(d):
        if not det_valid[i]:
            continue
        best = -1.0
        for j in range(len(gt_boxes)):
            if gt_valid[j]:
                v = _iou(det_boxes[i], gt_boxes[j])
                if v > best:
                    best, gt_of[i] = v, j
    labels = np.full((d, d), NONE)
    valid = np.zeros((d, d), bool)
    same = 0
    for i in range(d):
        for k in range(d):
            if i == k or gt_of[i] < 0 or gt_of[k] < 0:
                continue
            if gt_of[i] == gt_of[k]:
                same += 1
                continue
            valid[i, k] = True
            labels[i, k] = rel[gt_of[i], gt_of[k]]
    return labels, valid, gt_of, same


def _random_scenes(rng, b=8, d=7, m=5):
    """Integer boxes: GTs in [0, 200]^2 (some padding, one duplicated slot for ties),
    detections jittered GTs, a few far away (overlapping nothing), a few padding; random
    classes (other than their GT's too) and relations."""
    xy = rng.integers(0, 150, (b, m, 2))
    wh = rng.integers(10, 60, (b, m, 2))
    gt = np.concatenate([xy, xy + wh], -1).astype(np.float64)
    gt[:, 3] = gt[:, 1]                                  # slot 3 duplicates slot 1: ties
    gv = rng.uniform(size=(b, m)) < 0.85
    gv[:, 1] = gv[:, 3] = True
    gv[-1] = False                                       # an image without ground truth
    src = rng.integers(0, m, (b, d))
    det = np.take_along_axis(gt, src[..., None], 1) + rng.integers(-8, 9, (b, d, 4))
    det[..., 2:] = np.maximum(det[..., 2:], det[..., :2] + 2)
    far = rng.uniform(size=(b, d)) < 0.2
    det[far] = [400.0, 400.0, 430.0, 440.0]              # overlapping nothing
    dv = rng.uniform(size=(b, d)) < 0.85
    dc = rng.integers(1, 4, (b, d))
    gc = rng.integers(1, 4, (b, m))
    rel = rng.choice([PARENT, CHILD, NONE], (b, m, m))
    return det, dc, dv, gt, gc, gv, rel, far


def test_any_class_matching_and_pairs_equal_the_loop():
    rng = np.random.default_rng(0)
    det, dc, dv, gt, gc, gv, rel, far = _random_scenes(rng)
    f = jax.jit(lambda *a: relation_targets_for_detections(*a, match="max_iou_any_class"))
    labels, valid = map(np.asarray, f(jnp.asarray(det, jnp.float32), dc, dv,
                                      jnp.asarray(gt, jnp.float32), gc, gv, rel))
    assert labels.dtype == np.int32 and valid.shape == (8, 7, 7)
    same_total, tie_hits, far_hits, other_class = 0, 0, 0, 0
    for n in range(len(det)):
        want_labels, want_valid, gt_of, same = _authors_pairs(det[n], dv[n], gt[n], gv[n],
                                                               rel[n])
        np.testing.assert_array_equal(valid[n], want_valid, err_msg=f"image {n}")
        np.testing.assert_array_equal(labels[n], want_labels, err_msg=f"image {n}")
        same_total += same
        ok = gt_of >= 0
        tie_hits += int(np.sum(ok & (gt_of == 1)
                               & np.array([_iou(b, gt[n, 1]) > 0 for b in det[n]])))
        far_hits += int(np.sum(ok & far[n]))
        other_class += int(np.sum(ok & (dc[n] != gc[n][np.maximum(gt_of, 0)])))
    # the cases the rule decides are all there: two detections of one object (left out), ties
    # between two GT slots of the same box (the first), detections overlapping nothing (matched
    # anyway) and detections of another class than their GT's (matched anyway)
    assert same_total > 0 and tie_hits > 0 and far_hits > 0 and other_class > 0
    assert not valid[-1].any()                           # no ground truth, no pairs
    # the same-class IoU >= 0.5 rule gives other pairs: the comparison above tells them apart
    same_class = relation_targets_for_detections(det, dc, dv, gt, gc, gv, rel)[1]
    assert np.asarray(same_class).sum() < valid.sum()


def test_unknown_match_is_refused():
    with pytest.raises(ValueError, match="match must be one of"):
        relation_targets_for_detections(np.zeros((1, 2, 4)), np.ones((1, 2), int),
                                        np.ones((1, 2), bool), np.zeros((1, 2, 4)),
                                        np.ones((1, 2), int), np.ones((1, 2), bool),
                                        np.zeros((1, 2, 2), int), match="any")


def test_vmrd_config_takes_the_authors_online_pairs_and_synthetic_keeps_its_own():
    rel = get_config("vmrd").model.relation
    assert (rel.online_source, rel.online_proposals, rel.online_match) == (
        "proposals", 300, "max_iou_any_class")
    rel = get_config("synthetic").model.relation
    assert (rel.online_source, rel.online_match) == ("sampled_rois", "same_class_iou")


@pytest.mark.parametrize("field, value", [("online_source", "rois"),
                                          ("online_match", "iou"),
                                          ("online_proposals", 0)])
def test_bad_online_options_are_refused(tiny_root, field, value):
    cfg = tiny_paper_config(tiny_root)
    cfg.model.relation[field] = value
    model = build_model(cfg)
    with pytest.raises(ValueError, match=f"model.relation.{field}"):
        init_state(cfg, model)


NUM_PROPOSALS = 16   # fewer than the tiny config's 32 training proposals


@pytest.fixture(scope="module")
def online_forward(tiny_root):
    """One online train forward of the tiny paper config (configs/vmrd.py's online rules, the
    first NUM_PROPOSALS proposals), with the RPN's proposals, every object-head detection
    (input and output) and the relation stage's online detections recorded."""
    cfg = tiny_paper_config(tiny_root)
    cfg.model.relation.score_threshold = 0.0   # random weights: every detection takes part
    cfg.model.relation.online_proposals = NUM_PROPOSALS
    assert cfg.model.rpn.post_nms_train > NUM_PROPOSALS
    model = build_model(cfg)
    state, _ = init_state(cfg, model)
    batch = next(make_train_iterator(cfg, load_records(cfg, "trainval")))
    seen = {"rpn": [], "detect": [], "online": []}

    def record(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        m, name = context.module, context.method_name
        if isinstance(m, RPN) and name == "train":
            seen["rpn"].append(out)
        elif isinstance(m, ObjectBranch) and name == "detect":
            seen["detect"].append((args, out))
        elif isinstance(m, OP2L) and name == "train":
            seen["online"].append(args[3])
        return out

    with nn.intercept_methods(record):
        out, _ = model.apply({"params": state.params, "frozen": state.frozen}, batch,
                             jax.random.PRNGKey(3), True, method=MultiTaskNet.train_outputs,
                             mutable=["frozen"])
    return cfg, jax.device_get(batch), jax.device_get(seen), jax.device_get(out)


def test_online_detections_come_from_the_first_proposals(online_forward):
    _, _, seen, _ = online_forward
    (props, prop_valid, _), = seen["rpn"]
    (args, (det, _, _)), = seen["detect"]        # one detection pass, on the proposals
    _, rois, roi_valid = args[:3]
    np.testing.assert_array_equal(rois, props[:, :NUM_PROPOSALS])
    np.testing.assert_array_equal(roi_valid, prop_valid[:, :NUM_PROPOSALS])
    online, = seen["online"]
    for got, want in zip(online, det, strict=True):
        np.testing.assert_array_equal(got, want)
    assert online.valid.sum() >= 2


def test_online_pairs_of_the_forward_equal_the_loop(online_forward):
    cfg, batch, seen, out = online_forward
    online, = seen["online"]
    pi, pj = ordered_pairs(cfg.model.relation.max_objects)
    got = out.relation.online_pair_valid
    for n in range(len(got)):
        _, want, _, _ = _authors_pairs(np.asarray(online.boxes[n], np.float64),
                                       online.valid[n], batch["boxes"][n],
                                       batch["object_valid"][n], batch["relations"][n])
        np.testing.assert_array_equal(got[n], want[pi, pj], err_msg=f"image {n}")
    assert got.any()
