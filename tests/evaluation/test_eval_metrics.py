"""Detection AP and mAP with grasp on hand-made detection sets (answers worked out by hand)."""

from fractions import Fraction

import numpy as np
import pytest

from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.evaluation.metrics import (
    ap_all_points,
    ap_voc07,
    detection_metrics,
    evaluate_predictions,
    pr_curve,
)
from mtgrasp_jax.evaluation.predictions import ImagePrediction
from mtgrasp_jax.labels import NONE

CLASSES = ("__background__", "a", "b", "c")


def grasp_in(box, theta=0.0):
    """A 20x10 grasp at the box centre."""
    x1, y1, x2, y2 = box
    return [0.5 * (x1 + x2), 0.5 * (y1 + y2), 20.0, 10.0, theta]


def record(image_id, boxes, classes, grasps=None, owner=None):
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    n = len(boxes)
    if grasps is None:
        grasps = [grasp_in(b) for b in boxes]
        owner = list(range(n))
    return SceneRecord(
        image_id=image_id, image_path="", height=200, width=300, boxes=boxes,
        classes=np.asarray(classes, np.int32).reshape(-1), node_ids=np.arange(1, n + 1),
        grasps=np.asarray(grasps, np.float32).reshape(-1, 5),
        grasp_owner=np.asarray(owner, np.int32).reshape(-1),
        relations=np.full((n, n), NONE, np.int32))


def pred(boxes, classes, scores, grasps=None):
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if grasps is None:
        grasps = [grasp_in(b) for b in boxes]
    return ImagePrediction.from_pairs(boxes, classes, scores,
                                      np.asarray(grasps, np.float64).reshape(-1, 5))


# ---------------------------------------------------------------------------------------------
# AP on a known PR curve


def test_ap_known_curve_11pt_vs_all_points():
    # Ranked TP flags 1 0 1 0 0 1 with 4 GT:
    #   rank: 1     2     3     4     5     6
    #   rec : .25   .25   .5    .5    .5    .75
    #   prec: 1     .5    2/3   .5    .4    .5
    # envelope (max precision to the right): 1 at rec .25, 2/3 at .5, .5 at .75.
    # all points = .25*1 + .25*2/3 + .25*.5 = 0.541666...
    # 11-point: t = 0, .1, .2 -> 1 ; t = .3, .4, .5 -> 2/3 ; t = .6, .7 -> .5 ; t = .8, .9, 1 -> 0
    #   = (3 + 2 + 1) / 11 = 6/11 = 0.545454...
    rec, prec = pr_curve(np.array([1, 0, 1, 0, 0, 1], bool), 4)
    np.testing.assert_allclose(rec, [.25, .25, .5, .5, .5, .75])
    np.testing.assert_allclose(prec, [1, .5, 2 / 3, .5, .4, .5])
    assert ap_all_points(rec, prec) == pytest.approx(0.25 + 0.25 * 2 / 3 + 0.125)
    assert ap_voc07(rec, prec) == pytest.approx(6 / 11)


def test_ap_voc07_recall_exactly_on_threshold():
    # 10 GT, 3 TP then nothing: recall 0.3 must count for the threshold t = 0.3 (no float slip):
    # t = 0, .1, .2, .3 -> precision 1 -> 4/11.
    rec, prec = pr_curve(np.ones(3, bool), 10)
    assert ap_voc07(rec, prec) == pytest.approx(4 / 11)
    assert ap_all_points(rec, prec) == pytest.approx(0.3)


def test_ap_empty_and_perfect():
    rec, prec = pr_curve(np.zeros(0, bool), 3)
    assert ap_all_points(rec, prec) == 0.0 and ap_voc07(rec, prec) == 0.0
    rec, prec = pr_curve(np.ones(2, bool), 2)
    assert ap_all_points(rec, prec) == pytest.approx(1.0)
    assert ap_voc07(rec, prec) == pytest.approx(1.0)


# ---------------------------------------------------------------------------------------------
# Detection AP and mAP with grasp


def test_wrong_grasp_does_not_consume_gt_and_duplicate_is_fp():
    gt = [10, 10, 110, 110]
    recs = [record("0", [gt], [1])]
    # det 0 (0.9): exact box, grasp turned 90 deg (wrong); det 1 (0.8): IoU 0.81, correct grasp.
    shifted = [10, 10, 100, 100]  # IoU = 8100 / 10000 = 0.81
    wrong = grasp_in(gt, theta=90.0)
    p = {"0": pred([gt, shifted], [1, 1], [0.9, 0.8], [wrong, grasp_in(gt)])}
    m = detection_metrics(recs, p, CLASSES)
    a = m["per_class"]["a"]
    # Detection: det 0 TP, det 1 duplicate FP -> rec [1, 1], prec [1, .5] -> AP 100 (both).
    assert a["ap_voc07"] == pytest.approx(100.0)
    assert a["ap_all_points"] == pytest.approx(100.0)
    # With grasp: det 0 FP (GT stays free), det 1 TP -> rec [0, 1], prec [0, .5] -> AP 50.
    assert a["ap_with_grasp"] == pytest.approx(50.0)
    # Only class "a" has GT: the means are class a's APs.
    assert m["map_with_grasp"] == pytest.approx(50.0)
    assert m["num_classes_with_gt"] == 1


def test_duplicate_with_correct_grasp_is_fp_in_both():
    gt = [10, 10, 110, 110]
    recs = [record("0", [gt], [1])]
    p = {"0": pred([gt, gt], [1, 1], [0.9, 0.8])}
    # ranks TP FP with 1 GT: rec [1, 1], prec [1, .5] -> AP 100; 11-pt 100 as well.
    m = detection_metrics(recs, p, CLASSES)
    assert m["per_class"]["a"]["ap_with_grasp"] == pytest.approx(100.0)
    # AP does not see FPs ranked after full recall; an FP ranked before the TP does count:
    p = {"0": pred([[200, 200, 210, 210], gt], [1, 1], [0.9, 0.8])}
    # ranks FP TP: rec [0, 1], prec [0, .5] -> all points 50; 11-pt: every t -> .5 -> 50.
    m = detection_metrics(recs, p, CLASSES)
    assert m["per_class"]["a"]["ap_all_points"] == pytest.approx(50.0)
    assert m["per_class"]["a"]["ap_voc07"] == pytest.approx(50.0)
    assert m["per_class"]["a"]["ap_with_grasp"] == pytest.approx(50.0)


def test_grasp_tested_against_every_free_gt_over_threshold():
    # Two GT of class a, both IoU > .5 with the detection; the higher-IoU one (GT 0) has a grasp
    # at a different angle, GT 1's grasp matches the detection's grasp -> TP against GT 1.
    g0 = [10, 10, 110, 110]
    g1 = [10, 10, 100, 110]  # IoU with the detection (= g0): 9000 / 10000 = .9
    det = g0
    recs = [record("0", [g0, g1], [1, 1],
                   grasps=[grasp_in(g0, theta=60.0), grasp_in(det)], owner=[0, 1])]
    p = {"0": pred([det], [1], [0.9])}
    m = detection_metrics(recs, p, CLASSES)
    # with grasp: 1 TP of 2 GT -> rec .5 prec 1 -> AP 50.
    assert m["per_class"]["a"]["ap_with_grasp"] == pytest.approx(50.0)
    # and the detection took GT 1, so a second detection whose grasp fits GT 0 is also TP:
    p = {"0": pred([det, g0], [1, 1], [0.9, 0.8],
                   [grasp_in(det), grasp_in(g0, theta=60.0)])}
    m = detection_metrics(recs, p, CLASSES)
    assert m["per_class"]["a"]["ap_with_grasp"] == pytest.approx(100.0)


def test_iou_threshold_is_strict():
    gt = [0, 0, 100, 100]
    half = [0, 0, 50, 100]  # IoU exactly .5 -> not a match
    recs = [record("0", [gt], [1])]
    m = detection_metrics(recs, {"0": pred([half], [1], [0.9])}, CLASSES)
    assert m["per_class"]["a"]["ap_all_points"] == 0.0
    m = detection_metrics(recs, {"0": pred([[0, 0, 51, 100]], [1], [0.9])}, CLASSES)
    assert m["per_class"]["a"]["ap_all_points"] == pytest.approx(100.0)


def test_classes_without_detections_and_without_gt():
    # Class a: 1 GT, detected (AP 100). Class b: 1 GT, never detected (AP 0, in the mean).
    # Class c: no GT, one detection (AP None, not in the mean). Wrong-class hit on b's GT is FP
    # for c only.
    ga, gb = [0, 0, 50, 50], [100, 100, 150, 150]
    recs = [record("0", [ga, gb], [1, 2])]
    p = {"0": pred([ga, gb], [1, 3], [0.9, 0.8])}
    m = evaluate_predictions(recs, p, CLASSES)
    pc = m["per_class"]
    assert pc["a"]["ap_voc07"] == pytest.approx(100.0)
    assert pc["b"]["ap_voc07"] == 0.0 and pc["b"]["ap_with_grasp"] == 0.0
    assert pc["b"]["num_det"] == 0 and pc["b"]["num_gt"] == 1
    assert pc["c"]["ap_voc07"] is None and pc["c"]["num_det"] == 1
    # means over classes a and b: (100 + 0) / 2
    assert m["det_map_voc07"] == pytest.approx(50.0)
    assert m["det_map_all_points"] == pytest.approx(50.0)
    assert m["map_with_grasp"] == pytest.approx(50.0)


def test_pooling_over_images_sorted_by_score():
    # class a: image 0 has GT A0, image 1 has GT A1.
    # dets: (0.9, img 1, hit), (0.8, img 0, miss), (0.7, img 0, hit)
    # ranked TP FP TP with 2 GT: rec .5 .5 1 ; prec 1 .5 2/3
    # all points: .5*1 + .5*2/3 = 0.8333 ; 11-pt: t 0..0.5 (6) -> 1, t .6..1 (5) -> 2/3
    #   -> (6 + 10/3) / 11 = 28/33.
    box = [0, 0, 50, 50]
    recs = [record("0", [box], [1]), record("1", [box], [1])]
    p = {"0": pred([[100, 100, 120, 120], box], [1, 1], [0.8, 0.7]),
         "1": pred([box], [1], [0.9])}
    a = detection_metrics(recs, p, CLASSES)["per_class"]["a"]
    assert a["ap_all_points"] == pytest.approx(100 * (0.5 + 1 / 3))
    assert a["ap_voc07"] == pytest.approx(100 * 28 / 33)


# ---------------------------------------------------------------------------------------------
# Random cross-check against a brute-force implementation with exact fractions


def _iou_ref(a, b):
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _ap_reference(tp_flags, npos):
    """Exact APs: all points as sum over TPs of 1/npos times the max precision at or after that
    rank; 11-point by scanning the thresholds k/10 with exact recall fractions."""
    n = len(tp_flags)
    prec, rec = [], []
    ctp = 0
    for k, t in enumerate(tp_flags):
        ctp += t
        prec.append(Fraction(ctp, k + 1))
        rec.append(Fraction(ctp, npos))
    allp = sum((Fraction(1, npos) * max(prec[k:]) for k in range(n) if tp_flags[k]),
               Fraction(0))
    p11 = Fraction(0)
    for t in range(11):
        ps = [prec[k] for k in range(n) if rec[k] >= Fraction(t, 10)]
        p11 += max(ps) if ps else 0
    return float(allp), float(p11 / 11)


def _grasp_ok_reference(pg, gts):
    """Independent grasp test with shapely polygons: angle (mod 180) < 30 and Jaccard > .25."""
    from shapely.geometry import Polygon

    def poly(g):
        cx, cy, w, h, t = g
        u = np.array([np.cos(np.radians(t)), np.sin(np.radians(t))])
        v = np.array([-u[1], u[0]])
        c = np.array([cx, cy])
        return Polygon([c + su * u * w / 2 + sv * v * h / 2
                        for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])

    a = poly(pg)
    for g in gts:
        d = abs((pg[4] - g[4] + 90.0) % 180.0 - 90.0)
        b = poly(g)
        if d < 30 and a.intersection(b).area / a.union(b).area > 0.25:
            return True
    return False


def _grasp_flags_reference(recs, preds, dets, c):
    used = set()
    flags = []
    for _, i, d in dets:
        p, r = preds[str(i)], recs[i]
        cands = [(_iou_ref(p.boxes[d], r.boxes[j].astype(float)), j)
                 for j in range(r.num_objects) if r.classes[j] == c and (i, j) not in used]
        ok = False
        for o, j in sorted(cands, key=lambda t: -t[0]):
            if o > 0.5 and _grasp_ok_reference(p.grasps[d], r.grasps[r.grasp_owner == j]):
                used.add((i, j))
                ok = True
                break
        flags.append(int(ok))
    return flags


def test_random_detection_ap_matches_brute_force():
    rng = np.random.default_rng(0)
    total_tp = total_gtp = 0
    for trial in range(20):
        recs, preds = [], {}
        for i in range(4):
            ng = int(rng.integers(0, 4))
            gboxes = []
            for _ in range(ng):
                x, y = rng.uniform(0, 200, 2)
                gboxes.append([x, y, x + rng.uniform(20, 60), y + rng.uniform(20, 60)])
            gcls = rng.integers(1, 3, ng)
            recs.append(record(str(i), gboxes, gcls))
            nd = int(rng.integers(0, 6))
            dboxes = []
            for _ in range(nd):
                if gboxes and rng.random() < 0.7:
                    b = np.array(gboxes[int(rng.integers(len(gboxes)))])
                    b = b + rng.normal(0, 6, 4)
                    b[2:] = np.maximum(b[2:], b[:2] + 1)
                else:
                    x, y = rng.uniform(0, 200, 2)
                    b = np.array([x, y, x + 30, y + 30])
                dboxes.append(b.tolist())
            # grasps: the GT object's grasp at a random angle offset and shift (some pass)
            dgrasps = []
            for b in dboxes:
                g = np.array(grasp_in(b), float)
                g[:2] += rng.normal(0, 4, 2)
                g[4] = rng.choice([0.0, 10.0, 25.0, 40.0, 90.0])
                dgrasps.append(g)
            # distinct scores so that the ranking is unambiguous
            preds[str(i)] = pred(dboxes, rng.integers(1, 3, nd), rng.random(nd), dgrasps)
        m = detection_metrics(recs, preds, CLASSES)
        for c in (1, 2):
            dets = [(float(p.scores[d]), i, d) for i, (k, p) in enumerate(preds.items())
                    for d in range(p.num_detections) if p.classes[d] == c]
            dets.sort(key=lambda t: -t[0])
            npos = sum(int(np.sum(r.classes == c)) for r in recs)
            used = set()
            flags = []
            for _, i, d in dets:
                best, bj = -1.0, None
                for j in range(recs[i].num_objects):
                    if recs[i].classes[j] != c:
                        continue
                    o = _iou_ref(preds[str(i)].boxes[d], recs[i].boxes[j].astype(float))
                    if o > best:
                        best, bj = o, j
                ok = bj is not None and best > 0.5 and (i, bj) not in used
                if ok:
                    used.add((i, bj))
                flags.append(int(ok))
            e = m["per_class"][CLASSES[c]]
            total_tp += sum(flags)
            gflags = _grasp_flags_reference(recs, preds, dets, c)
            total_gtp += sum(gflags)
            if npos == 0:
                assert e["ap_voc07"] is None, trial
                continue
            allp, p11 = _ap_reference(flags, npos) if flags else (0.0, 0.0)
            assert e["ap_all_points"] == pytest.approx(100 * allp, abs=1e-9), trial
            assert e["ap_voc07"] == pytest.approx(100 * p11, abs=1e-9), trial
            gallp = _ap_reference(gflags, npos)[0] if gflags else 0.0
            assert e["ap_with_grasp"] == pytest.approx(100 * gallp, abs=1e-9), trial
    assert total_tp > 20 and 5 < total_gtp < total_tp  # the cases are not degenerate


def test_random_pr_curves_match_brute_force():
    rng = np.random.default_rng(1)
    for _ in range(200):
        n = int(rng.integers(1, 30))
        flags = (rng.random(n) < rng.random()).astype(int)
        npos = int(flags.sum() + rng.integers(0, 5))
        if npos == 0:
            continue
        rec, prec = pr_curve(flags.astype(bool), npos)
        allp, p11 = _ap_reference(list(flags), npos)
        assert ap_all_points(rec, prec) == pytest.approx(allp, abs=1e-12)
        assert ap_voc07(rec, prec) == pytest.approx(p11, abs=1e-12)


def test_evaluate_predictions_rejects_unknown_image():
    recs = [record("0", [[0, 0, 10, 10]], [1])]
    with pytest.raises(ValueError, match="image 9"):
        evaluate_predictions(recs, {"9": ImagePrediction.empty()}, CLASSES)
