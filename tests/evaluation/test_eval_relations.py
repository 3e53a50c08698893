"""Relationship metrics (Obj. Rec., Obj. Prec., Image Acc.) on hand-made scenes."""

import numpy as np
import pytest

from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.evaluation.predictions import ImagePrediction
from mtgrasp_jax.evaluation.relations import (
    detection_outcome,
    image_relation_counts,
    match_detections,
    relation_metrics,
)
from mtgrasp_jax.labels import CHILD, NONE, PARENT

B0, B1, B2 = [0, 0, 50, 50], [100, 0, 150, 50], [0, 100, 50, 150]
FAR = [200, 200, 250, 250]


def record(image_id, boxes, classes, pairs=()):
    """GT with relations from (i, j, rel) triples, mirrored."""
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    n = len(boxes)
    rel = np.full((n, n), NONE, np.int32)
    for i, j, r in pairs:
        rel[i, j] = r
        rel[j, i] = {PARENT: CHILD, CHILD: PARENT, NONE: NONE}[r]
    return SceneRecord(image_id, "", 300, 300, boxes, np.asarray(classes, np.int32),
                       np.arange(n), np.zeros((0, 5), np.float32), np.zeros((0,), np.int32), rel)


def pred(boxes, classes, scores, pairs=()):
    n = len(boxes)
    return ImagePrediction.from_pairs(np.asarray(boxes, float).reshape(-1, 4), classes, scores,
                                      np.zeros((n, 5)), pairs)


def test_hand_computed_split():
    # Image "a": 3 objects; 1 lies on 0, 2 lies on 1: (0,1) PARENT, (1,2) PARENT, (0,2) NONE.
    # Predicted: (0,1) PARENT (right), (1,2) missing -> NONE (wrong), (0,2) NONE (right), and a
    # fourth detection with score 0.4 (below the threshold, ignored) -> tp 2, fp 1, n_gt 3, not
    # accurate.
    ra = record("a", [B0, B1, B2], [1, 2, 3], [(0, 1, PARENT), (1, 2, PARENT)])
    pa = pred([B0, B1, B2, FAR], [1, 2, 3, 1], [0.9, 0.8, 0.7, 0.4], [(0, 1, PARENT)])
    assert image_relation_counts(ra, pa) == (2, 1, 3)
    # Image "b": 2 objects, one detection -> no pair: tp 0, fp 0, n_gt 1, not accurate.
    rb = record("b", [B0, B1], [1, 1], [(0, 1, CHILD)])
    pb = pred([B0], [1], [0.9])
    assert image_relation_counts(rb, pb) == (0, 0, 1)
    # Image "c": 2 objects, detected in the other order, relation given as (1, 0) CHILD, i.e.
    # det 1 (= GT 0) is child of det 0 (= GT 1) <=> GT (0, 1) is CHILD: right -> tp 1, accurate.
    rc = record("c", [B0, B1], [1, 2], [(0, 1, CHILD)])
    pc = pred([B1, B0], [2, 1], [0.9, 0.95], [(1, 0, CHILD)])
    assert image_relation_counts(rc, pc) == (1, 0, 1)
    # Image "d": 1 object, not in the predictions -> tp 0 fp 0 n_gt 0 -> accurate.
    rd = record("d", [B0], [1])
    m = relation_metrics([ra, rb, rc, rd], {"a": pa, "b": pb, "c": pc})
    # sums: tp 3, fp 1, n_gt 5 -> recall 60, precision 75; accurate: c, d -> 2/4 = 50.
    assert m["rel_tp"] == 3 and m["rel_fp"] == 1 and m["rel_num_gt_pairs"] == 5
    assert m["obj_recall"] == pytest.approx(60.0)
    assert m["obj_precision"] == pytest.approx(75.0)
    assert m["image_acc"] == pytest.approx(50.0)
    assert m["image_acc_by_count"] == {"1": [1, 1], "2": [1, 2], "3": [0, 1], "4": [0, 0],
                                       "5": [0, 0]}
    assert list(m["image_acc_by_count"]) == ["1", "2", "3", "4", "5"]


def test_unmatched_detection_makes_fp_pairs():
    # 2 GT objects, both detected and right, plus a third detection of the wrong class on GT 0's
    # box: pairs (0,1) TP, (0,2) and (1,2) FP since det 2 is unmatched -> (1, 2, 1), inaccurate.
    r = record("x", [B0, B1], [1, 2], [(0, 1, PARENT)])
    p = pred([B0, B1, B0], [1, 2, 3], [0.9, 0.8, 0.7], [(0, 1, PARENT)])
    assert image_relation_counts(r, p) == (1, 2, 1)
    # the same with a duplicate of the right class: the duplicate finds no free GT -> FP pairs
    p = pred([B0, B1, B0], [1, 2, 1], [0.9, 0.8, 0.7], [(0, 1, PARENT), (2, 1, PARENT)])
    assert image_relation_counts(r, p) == (1, 2, 1)


def test_threshold_is_strict_and_no_detections():
    r = record("x", [B0, B1], [1, 2], [(0, 1, PARENT)])
    p = pred([B0, B1], [1, 2], [0.9, 0.5], [(0, 1, PARENT)])
    assert image_relation_counts(r, p, 0.5) == (0, 0, 1)
    assert image_relation_counts(r, p, 0.49) == (1, 0, 1)
    m = relation_metrics([r], {})
    # no detected pair anywhere: precision undefined -> 0.0 by rule; recall 0; image inaccurate
    assert (m["obj_recall"], m["obj_precision"], m["image_acc"]) == (0.0, 0.0, 0.0)
    assert relation_metrics([], {})["image_acc"] == 0.0


def test_matching_by_score_order_highest_iou():
    # Two detections of class 1 both overlapping GT 0 (IoU .9 and 1.0) and GT 1 only with det 1.
    g = [[0, 0, 100, 100], [0, 0, 100, 60]]
    d = [[0, 0, 100, 90], [0, 0, 100, 100]]
    # IoU(d0, g0) = .9, IoU(d0, g1) = 60/90 = .667; IoU(d1, g0) = 1, IoU(d1, g1) = .6
    # order d0, d1: d0 takes g0 (highest), d1 takes g1 (.6).
    np.testing.assert_array_equal(match_detections(d, [1, 1], g, [1, 1]), [0, 1])
    # order d1, d0: d1 takes g0, d0 takes g1 (.667).
    np.testing.assert_array_equal(match_detections(d[::-1], [1, 1], g, [1, 1]), [0, 1])
    # class mismatch -> unmatched
    np.testing.assert_array_equal(match_detections(d, [2, 2], g, [1, 1]), [-1, -1])
    # relation_counts sorts by score: the lower-index det with the lower score goes second.
    r = record("x", g, [1, 1], [(0, 1, PARENT)])
    # det 0 (score .6) box d1 -> second -> gets g1; det 1 (score .9) box d0 -> first -> g0.
    # so det pair (0, 1) corresponds to GT (1, 0): GT label CHILD.
    p = pred([d[1], d[0]], [1, 1], [0.6, 0.9], [(0, 1, CHILD)])
    assert image_relation_counts(r, p) == (1, 0, 1)
    p = pred([d[1], d[0]], [1, 1], [0.6, 0.9], [(0, 1, PARENT)])
    assert image_relation_counts(r, p) == (0, 1, 1)


def test_detection_outcomes_hand_worked():
    # "a": 3 GT, all detected (the 4th detection is below 0.5), one pair wrong -> exact, not
    # accurate. "b": 2 GT, one detected -> missed only (GT 1, class 1). "c": both detected in
    # the other order -> exact and accurate. "e": GT 0 found, GT 1 (class 2) detected as class 3
    # -> one missed and one extra. "f": a duplicate of the right class -> extra only.
    ra = record("a", [B0, B1, B2], [1, 2, 3], [(0, 1, PARENT), (1, 2, PARENT)])
    pa = pred([B0, B1, B2, FAR], [1, 2, 3, 1], [0.9, 0.8, 0.7, 0.4], [(0, 1, PARENT)])
    rb = record("b", [B0, B1], [1, 1], [(0, 1, CHILD)])
    pb = pred([B0], [1], [0.9])
    rc = record("c", [B0, B1], [1, 2], [(0, 1, CHILD)])
    pc = pred([B1, B0], [2, 1], [0.9, 0.95], [(1, 0, CHILD)])
    re_ = record("e", [B0, B1], [1, 2])
    pe = pred([B0, B1], [1, 3], [0.9, 0.8])
    rf = record("f", [B0, B1], [1, 2])
    pf = pred([B0, B1, B0], [1, 2, 1], [0.9, 0.8, 0.7])
    missed, extra = detection_outcome(rb, pb)
    assert list(missed) == [1] and extra == 0
    missed, extra = detection_outcome(re_, pe)
    assert list(missed) == [1] and extra == 1
    missed, extra = detection_outcome(rf, pf)
    assert list(missed) == [] and extra == 1
    missed, extra = detection_outcome(rb, None)  # no prediction: everything missed
    assert list(missed) == [0, 1] and extra == 0

    m = relation_metrics([ra, rb, rc, re_, rf],
                         {"a": pa, "b": pb, "c": pc, "e": pe, "f": pf})
    o = m["detection_outcomes"]
    assert {k: o[k] for k in ("exact", "exact_relations_right", "missed_only", "extra_only",
                              "missed_and_extra")} == dict(
        exact=2, exact_relations_right=1, missed_only=1, extra_only=1, missed_and_extra=1)
    # class 1: a0, b0, b1, c0, e0, f0 -> 6 GT, b's second missed; class 2: a1, c1, e1, f1 ->
    # e1 missed; class 3: a2.
    assert o["missed_by_class"] == {"1": [1, 6], "2": [1, 4], "3": [0, 1]}
    assert m["image_acc"] == pytest.approx(20.0)  # only "c"
