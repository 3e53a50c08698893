"""``protocol="ours"`` against ``protocol="authors"``: each of the five rules where they differ,
worked out by hand in both protocols; agreement where none of the five arises; and the authors'
protocol against an independent re-statement of their code (``authors_reference.py``)."""

import math

import authors_reference as ref
import numpy as np
import pytest

from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.evaluation.annotated_relations import one_sided_matrix
from mtgrasp_jax.evaluation.metrics import (
    ap_voc07,
    detection_metrics,
    evaluate_predictions,
    pr_curve,
)
from mtgrasp_jax.evaluation.predictions import ImagePrediction
from mtgrasp_jax.evaluation.protocol import box_iou, voc07_thresholds
from mtgrasp_jax.evaluation.relations import image_relation_counts, relation_metrics
from mtgrasp_jax.labels import CHILD, NONE, PARENT

CLASSES = ("__background__", "a", "b", "c")
BOTH = ("ours", "authors")


def mirrored(nodes, fathers, children):
    """The reader's mirrored matrix, restated: PARENT at (i, j) if either side says so."""
    n = len(nodes)
    rel = np.full((n, n), NONE, np.int32)
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            if nodes[j] in children[i] or nodes[i] in fathers[j]:
                rel[i, j] = PARENT
            elif nodes[j] in fathers[i] or nodes[i] in children[j]:
                rel[i, j] = CHILD
    return rel


def scene(image_id, boxes, classes, nodes=None, fathers=None, children=None, grasps=None,
          grasp_nodes=None):
    """A SceneRecord and its one-sided relation matrix; by default each object one grasp at its
    box centre (20 x 10, theta 0) and no relations."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    n = len(boxes)
    nodes = list(range(1, n + 1)) if nodes is None else list(nodes)
    fathers = fathers or [[] for _ in range(n)]
    children = children or [[] for _ in range(n)]
    if grasps is None:
        grasps = [[(b[0] + b[2]) / 2, (b[1] + b[3]) / 2, 20.0, 10.0, 0.0] for b in boxes]
        grasp_nodes = nodes
    owner = [nodes.index(k) for k in grasp_nodes]
    rec = SceneRecord(image_id, "", 400, 600, boxes.astype(np.float32),
                      np.asarray(classes, np.int32).reshape(-1), np.asarray(nodes, np.int32),
                      np.asarray(grasps, np.float32).reshape(-1, 5),
                      np.asarray(owner, np.int32), mirrored(nodes, fathers, children))
    return rec, one_sided_matrix(nodes, fathers, children)


def pred(boxes, classes, scores, grasps=None, pairs=()):
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if grasps is None:
        grasps = [[(b[0] + b[2]) / 2, (b[1] + b[3]) / 2, 20.0, 10.0, 0.0] for b in boxes]
    return ImagePrediction.from_pairs(boxes, classes, scores,
                                      np.asarray(grasps, np.float64).reshape(-1, 5), pairs)


def run(scenes, preds, protocol, threshold=0.5):
    recs = [s[0] for s in scenes]
    return evaluate_predictions(recs, preds, CLASSES, threshold, protocol,
                                one_sided={r.image_id: s[1] for r, s in zip(recs, scenes,
                                                                           strict=True)})


# ---------------------------------------------------------------------------------------------
# Rule 1: relation GT from the first object's own lists, pairs in class-then-score order


def test_rule1_one_sided_relation():
    # GT: object 0 "box" (class a, node 5), object 1 "phone" (class b, node 7) lies on it. Only
    # the phone's <father> lists 5; the box's <children> is empty. Mirrored GT: (box, phone)
    # PARENT. One-sided: (box, phone) NONE (the box lists nothing), (phone, box) CHILD.
    box, phone = [0, 0, 100, 100], [200, 0, 300, 100]
    s = scene("x", [box, phone], [1, 2], nodes=[5, 7], fathers=[[], [5]], children=[[], []])
    np.testing.assert_array_equal(s[1], [[NONE, NONE], [CHILD, NONE]])
    np.testing.assert_array_equal(s[0].relations, [[NONE, PARENT], [CHILD, NONE]])
    # Detections: det 0 the phone (class b, score .95), det 1 the box (class a, .9); predicted
    # "the box is the phone's parent" (right).
    right = pred([phone, box], [2, 1], [0.95, 0.9], pairs=[(1, 0, PARENT)])
    # ours: by score, det 0 (phone) first: pred (0, 1) CHILD vs mirrored GT (phone, box) CHILD
    #   -> TP: tp 1, fp 0, n_gt 1 -> Obj. Rec. 100, Prec. 100, Image Acc. 100.
    # authors: class order, det 1 (the box, class a) first: pred (1, 0) PARENT vs the box's own
    #   lists, which do not name node 7 -> NONE -> FP: tp 0, fp 1 -> 0, 0, 0.
    m = {p: run([s], {"x": right}, p) for p in BOTH}
    assert (m["ours"]["rel_tp"], m["ours"]["rel_fp"], m["ours"]["image_acc"]) == (1, 0, 100.0)
    assert (m["authors"]["rel_tp"], m["authors"]["rel_fp"], m["authors"]["image_acc"]) == (
        0, 1, 0.0)
    assert m["authors"]["obj_recall"] == 0.0 and m["authors"]["obj_precision"] == 0.0
    # Predicting "none" for the pair: ours FP (GT parent), authors TP (GT read as none).
    none = pred([phone, box], [2, 1], [0.95, 0.9])
    assert image_relation_counts(s[0], none, protocol="ours") == (0, 1, 1)
    assert image_relation_counts(s[0], none, protocol="authors", gt_relations=s[1]) == (1, 0, 1)
    # The same relation written on the box's side only (<children> 7): the authors read the box
    # first and find it -> TP for the right prediction, as ours.
    s2 = scene("x", [box, phone], [1, 2], nodes=[5, 7], fathers=[[], []], children=[[7], []])
    assert image_relation_counts(s2[0], right, protocol="authors", gt_relations=s2[1]) == (
        1, 0, 1)
    # The score does not decide the order under "authors": the phone (class b) scoring below
    # the box changes nothing (box still first -> FP with s); in ours it changes nothing either.
    low = pred([phone, box], [2, 1], [0.6, 0.9], pairs=[(1, 0, PARENT)])
    assert image_relation_counts(s[0], low, protocol="authors", gt_relations=s[1]) == (0, 1, 1)
    assert image_relation_counts(s[0], low, protocol="ours") == (1, 0, 1)


def test_rule1_order_is_class_then_score():
    # Three objects of classes b, a, a (nodes 1, 2, 3); 2 lies on 1 and 3 lies on 2, each
    # written on the child's side only (<father>). One-sided GT: (2, 1) CHILD, (3, 2) CHILD, the
    # rest NONE. Detections exact, scores: obj 1 .7, obj 2 .8, obj 3 .9; predictions right.
    b1, b2, b3 = [0, 0, 80, 80], [100, 0, 180, 80], [200, 0, 280, 80]
    s = scene("x", [b1, b2, b3], [2, 1, 1], nodes=[1, 2, 3],
              fathers=[[], [1], [2]], children=[[], [], []])
    p = pred([b1, b2, b3], [2, 1, 1], [0.7, 0.8, 0.9],
             pairs=[(0, 1, PARENT), (1, 2, PARENT)])
    # authors' order: class a first by score -> obj 3 (.9), obj 2 (.8), then class b: obj 1.
    #   (3, 2): obj 3's own father list has node 2 -> CHILD; pred (3, 2) CHILD -> TP.
    #   (3, 1): NONE, pred NONE -> TP.  (2, 1): obj 2's father has 1 -> CHILD = pred -> TP.
    #   -> (3, 0, 3): every pair is read from the child's side, all right.
    assert image_relation_counts(s[0], p, protocol="authors", gt_relations=s[1]) == (3, 0, 3)
    # Score order instead (3, 2, 1) would read the same pairs; give obj 1 the top score: the
    # authors still put class a first, ours puts obj 1 first. Both 3 TP: ours reads the mirrored
    # GT; the authors' order is unchanged by the score of the class-b object.
    p2 = pred([b1, b2, b3], [2, 1, 1], [0.99, 0.8, 0.9],
              pairs=[(0, 1, PARENT), (1, 2, PARENT)])
    assert image_relation_counts(s[0], p2, protocol="authors", gt_relations=s[1]) == (3, 0, 3)
    assert image_relation_counts(s[0], p2, protocol="ours") == (3, 0, 3)
    # Swap the classes (a, b, b): the authors' order becomes obj 1 (class a), obj 3, obj 2 ->
    # (1, 3) NONE right; (1, 2): obj 1 lists nothing -> NONE, pred PARENT -> FP; (3, 2): obj 3's
    # father has 2 -> CHILD right -> (2, 1, 3). Ours (mirrored GT) stays (3, 0, 3).
    s3 = scene("x", [b1, b2, b3], [1, 2, 2], nodes=[1, 2, 3],
               fathers=[[], [1], [2]], children=[[], [], []])
    p3 = pred([b1, b2, b3], [1, 2, 2], [0.7, 0.8, 0.9],
              pairs=[(0, 1, PARENT), (1, 2, PARENT)])
    assert image_relation_counts(s3[0], p3, protocol="authors", gt_relations=s3[1]) == (2, 1, 3)
    assert image_relation_counts(s3[0], p3, protocol="ours") == (3, 0, 3)


# ---------------------------------------------------------------------------------------------
# Rule 2: mAP with grasp, GT in annotation order take detections vs detections take GT


def test_rule2_one_detection_over_two_same_class_objects():
    # Two class-a objects g0 = [0,0,100,100], g1 = [20,0,120,100]; their grasps and the
    # detections' grasps are the same (60, 50, 20, 10, 0), so every grasp is correct.
    # d0 = [15,0,115,100] (score .9): IoU with g0 8500/11500 = .739, with g1 9500/10500 = .905
    #   ("+1": 86*101/(116*101) = .741 and 96/106 = .906).
    # d1 = [-20,0,80,100] (score .8): IoU with g0 8000/12000 = .667, with g1 6000/14000 = .429
    #   ("+1": 81/121 = .669 and 61/141 = .433).
    # ours: d0 takes its highest-IoU free GT, g1; d1 takes g0 -> TP TP -> AP with grasp 100.
    # authors: g0 (first in the annotation) takes the first free detection over .5, d0; g1 then
    #   has only d1 at .433 -> flags TP FP, 2 GT: rec .5 .5, prec 1 .5 -> AP 50.
    g = [[0, 0, 100, 100], [20, 0, 120, 100]]
    grasp = [60.0, 50.0, 20.0, 10.0, 0.0]
    s = scene("x", g, [1, 1], grasps=[grasp, grasp], grasp_nodes=[1, 2])
    p = {"x": pred([[15, 0, 115, 100], [-20, 0, 80, 100]], [1, 1], [0.9, 0.8], [grasp, grasp])}
    m = {q: run([s], p, q) for q in BOTH}
    assert m["ours"]["per_class"]["a"]["ap_with_grasp"] == pytest.approx(100.0)
    assert m["authors"]["per_class"]["a"]["ap_with_grasp"] == pytest.approx(50.0)
    # the detection AP matches each detection with its best GT in both: d0 -> g1, d1 -> g0: 100
    for q in BOTH:
        assert m[q]["per_class"]["a"]["ap_all_points"] == pytest.approx(100.0)
    # With g1 first in the annotation the authors' g1 takes d0 and g0 takes d1 -> 100 as ours.
    s_rev = scene("x", g[::-1], [1, 1], grasps=[grasp, grasp], grasp_nodes=[1, 2])
    assert run([s_rev], p, "authors")["per_class"]["a"]["ap_with_grasp"] == pytest.approx(100.0)
    assert run([s_rev], p, "ours")["per_class"]["a"]["ap_with_grasp"] == pytest.approx(100.0)


def test_rule2_wrong_grasp_leaves_gt_free_in_both():
    # One GT; det 0 (.9) exact box, grasp turned 90 degrees (wrong); det 1 (.8) exact, right
    # grasp. ours: det 0 FP (GT stays free), det 1 TP. authors: the GT tries det 0 (grasp
    # wrong), then det 1 -> TP. Both: flags FP TP -> rec 0 1, prec 0 .5 -> AP 50.
    box = [0, 0, 100, 100]
    s = scene("x", [box], [1])
    wrong = [50.0, 50.0, 20.0, 10.0, 90.0]
    p = {"x": pred([box, box], [1, 1], [0.9, 0.8], [wrong, [50.0, 50.0, 20.0, 10.0, 0.0]])}
    for q in BOTH:
        assert run([s], p, q)["per_class"]["a"]["ap_with_grasp"] == pytest.approx(50.0), q


# ---------------------------------------------------------------------------------------------
# Rule 3: mAP with grasp counts GT only in images with a detection of the class


def test_rule3_gt_counting_and_classes_left_out():
    # Image 0: a class-a object, detected with a right grasp. Image 1: a class-a object, no
    # detection. Image 2: a class-b object, no detection; the only class-b detection lies in
    # image 3, which has no object.
    # ours: a: 2 GT, 1 TP -> rec .5 prec 1 -> AP 50; b: 1 GT, its detection FP -> AP 0;
    #   mean over a, b = 25 (2 classes).
    # authors: a: GT counted in image 0 only -> 1 GT, 1 TP -> AP 100; b: counted GT 0 (image 3
    #   has its detection but no b object) -> recall 0/0 = NaN -> left out; mean = 100 (1 class).
    box = [0, 0, 50, 50]
    scenes = [scene("0", [box], [1]), scene("1", [box], [1]), scene("2", [box], [2]),
              scene("3", [], [])]
    p = {"0": pred([box], [1], [0.9]), "3": pred([box], [2], [0.7])}
    m = {q: run(scenes, p, q) for q in BOTH}
    o, a = m["ours"], m["authors"]
    assert o["per_class"]["a"]["ap_with_grasp"] == pytest.approx(50.0)
    assert o["per_class"]["b"]["ap_with_grasp"] == 0.0
    assert o["map_with_grasp"] == pytest.approx(25.0) and o["num_classes_map_with_grasp"] == 2
    assert a["per_class"]["a"]["ap_with_grasp"] == pytest.approx(100.0)
    assert a["per_class"]["a"]["num_gt_counted"] == 1 and o["per_class"]["a"]["num_gt_counted"] == 2
    assert a["per_class"]["b"]["ap_with_grasp"] is None
    assert a["map_with_grasp"] == pytest.approx(100.0) and a["num_classes_map_with_grasp"] == 1
    # The detection mAP counts every GT in both: a: 1 TP of 2 -> all points 50, VOC07 t = 0..0.5
    # -> 6/11; b: 0 -> means 25 and 300/11.
    for q in BOTH:
        assert m[q]["det_map_all_points"] == pytest.approx(25.0)
        assert m[q]["det_map_voc07"] == pytest.approx(100 * 3 / 11)


# ---------------------------------------------------------------------------------------------
# Rule 4: the VOC07 thresholds


def test_rule4_voc07_thresholds_by_hand():
    t = voc07_thresholds("authors")
    assert t[3] > 0.3 and t[6] > 0.6 and t[7] > 0.7  # np.arange's rounding
    assert t[1] == 0.1 and t[2] == 0.2 and t[5] == 0.5
    # 10 GT, the first k detections right and no more: precision 1 up to recall k/10.
    # k = 3: ours t = 0, .1, .2, .3 -> 4/11; authors miss t = .3 -> 3/11.
    # k = 6: ours 7/11; authors miss .3? no, recall .6 >= .30000000000000004; miss .6 -> 6/11.
    # k = 7: ours 8/11; authors: .6000000000000001 <= .7, .7000000000000001 > .7 -> 7/11.
    # k = 5: every threshold is exact or below -> 6/11 in both.
    for k, ours, theirs in ((3, 4, 3), (6, 7, 6), (7, 8, 7), (5, 6, 6)):
        rec, prec = pr_curve(np.ones(k, bool), 10)
        assert ap_voc07(rec, prec, "ours") == pytest.approx(ours / 11), k
        assert ap_voc07(rec, prec, "authors") == pytest.approx(theirs / 11), k


def test_rule4_through_the_detection_metrics():
    # One image with 10 class-a objects in a row; 3 exact detections -> recall 0.3 at the end.
    boxes = [[60 * k, 0, 60 * k + 50, 50] for k in range(10)]
    recs = [scene("x", boxes, [1] * 10)[0]]
    p = {"x": pred(boxes[:3], [1, 1, 1], [0.9, 0.8, 0.7])}
    o = detection_metrics(recs, p, CLASSES, "ours")["per_class"]["a"]
    a = detection_metrics(recs, p, CLASSES, "authors")["per_class"]["a"]
    assert o["ap_voc07"] == pytest.approx(400 / 11) and a["ap_voc07"] == pytest.approx(300 / 11)
    assert o["ap_all_points"] == pytest.approx(30.0) == a["ap_all_points"]


# ---------------------------------------------------------------------------------------------
# Rule 5: "+1" box IoU


def test_rule5_plus_one_iou_by_hand():
    # GT [0,0,100,100], detection [0,0,50,100]: ours 5000 / 10000 = .5 exactly (not > .5);
    # "+1": intersection 51 * 101 = 5151, union 101 * 101 + 5151 - 5151 = 10201 -> .50495.
    gt, det = [0, 0, 100, 100], [0, 0, 50, 100]
    assert box_iou([det], [gt], "ours")[0, 0] == 0.5
    assert box_iou([det], [gt], "authors")[0, 0] == pytest.approx(5151 / 10201)
    grasp = [25.0, 50.0, 20.0, 10.0, 0.0]
    s = scene("x", [gt], [1], grasps=[grasp], grasp_nodes=[1])
    p = {"x": pred([det], [1], [0.9], [grasp])}
    m = {q: run([s], p, q) for q in BOTH}
    # ours: no match -> every AP 0; authors: a match with a right grasp -> 100.
    for key in ("ap_voc07", "ap_all_points", "ap_with_grasp"):
        assert m["ours"]["per_class"]["a"][key] == 0.0, key
        assert m["authors"]["per_class"]["a"][key] == pytest.approx(100.0), key


def test_rule5_in_the_relation_matching():
    # Objects a [0,0,100,100] and b [200,0,300,100], b lies on a (written on both sides).
    # Detections [0,0,50,100] (a, IoU .5 / .505) and b exact, relation right.
    # ours: det 0 matches nothing -> the pair is FP: (0, 1, 1). authors: both match -> (1, 0, 1).
    s = scene("x", [[0, 0, 100, 100], [200, 0, 300, 100]], [1, 2], fathers=[[], [1]],
              children=[[2], []])
    p = pred([[0, 0, 50, 100], [200, 0, 300, 100]], [1, 2], [0.9, 0.8], pairs=[(0, 1, PARENT)])
    assert image_relation_counts(s[0], p, protocol="ours") == (0, 1, 1)
    assert image_relation_counts(s[0], p, protocol="authors", gt_relations=s[1]) == (1, 0, 1)
    # the detection-outcome diagnostic follows the protocol's matching too
    o = {q: relation_metrics([s[0]], {"x": p}, 0.5, q, {"x": s[1]})["detection_outcomes"]
         for q in BOTH}
    assert o["ours"]["missed_and_extra"] == 1 and o["authors"]["exact"] == 1


def test_rule5_ties_in_the_relation_matching():
    # Two class-a objects [0,0,100,100] and [20,0,120,100] (nodes 1, 2), a class-b object
    # [300,0,400,100] lying on object 1 (written on both sides). Detection 0 (a, .9)
    # [10,0,110,100] has the same IoU with both a objects (9000/11000, "+1" 91*101/(111*101));
    # ours gives it the first (object 0), theirs the last (object 1). Detection 1 (b, .8) is
    # exact; predicted: det 1 lies on det 0 (det 0 PARENT of det 1).
    # ours: (det 0, det 1) = GT (0, 2): object 2 lies on object 1, not 0 -> NONE -> FP.
    # authors: det 0 = object 1; (det 0, det 1) = object 1's own list: children [3] -> PARENT
    #   -> TP.
    s = scene("x", [[0, 0, 100, 100], [20, 0, 120, 100], [300, 0, 400, 100]], [1, 1, 2],
              nodes=[1, 2, 3], fathers=[[], [], [2]], children=[[], [3], []])
    p = pred([[10, 0, 110, 100], [300, 0, 400, 100]], [1, 2], [0.9, 0.8],
             pairs=[(0, 1, PARENT)])
    assert image_relation_counts(s[0], p, protocol="ours") == (0, 1, 3)
    assert image_relation_counts(s[0], p, protocol="authors", gt_relations=s[1]) == (1, 0, 3)


def test_protocol_is_recorded_and_checked():
    s = scene("x", [[0, 0, 10, 10]], [1])
    assert run([s], {}, "authors")["protocol"] == "authors"
    assert run([s], {}, "ours")["protocol"] == "ours"
    with pytest.raises(ValueError, match="protocol"):
        run([s], {}, "theirs")


# ---------------------------------------------------------------------------------------------
# Random prediction sets


CELL = 120


def random_split(rng, n_images, situations):
    """Scenes and predictions on a 4 x 4 grid of 120-pixel cells, integer GT boxes.

    ``situations=False`` avoids the five rules' situations: relations written on both sides,
    same-class objects in different cells (no detection overlaps two above .5), every class of
    an image detected at least once there, detections close to their object or in empty cells
    (no IoU near .5), scores distinct. ``situations=True`` writes relations on one side at
    random, adds overlapping same-class objects, lets classes go undetected and shifts boxes
    more.
    """
    scenes, preds, images = [], {}, []
    for n in range(n_images):
        k = int(rng.integers(2, 6))
        cells = rng.permutation(16)
        boxes, classes = [], []
        for c in cells[:k]:
            x0, y0 = (c % 4) * CELL + 10, (c // 4) * CELL + 10
            w, h = rng.integers(40, 90, 2)
            boxes.append([x0, y0, x0 + w, y0 + h])
            classes.append(int(rng.integers(1, 4)))
        if situations and rng.random() < 0.6:  # a same-class object overlapping object 0
            dx = int(rng.integers(4, 16))
            b = boxes[0]
            boxes.append([b[0] + dx, b[1], b[2] + dx, b[3]])
            classes.append(classes[0])
            k += 1
        nodes = [int(v) for v in rng.permutation(np.arange(1, 40))[:k]]
        fathers, children = [[] for _ in range(k)], [[] for _ in range(k)]
        for i in range(k):
            for j in range(i + 1, k):
                r = rng.random()
                if r > 0.5:
                    continue
                top, bottom = (j, i) if r < 0.3 else (i, j)  # top lies on bottom
                side = rng.integers(3) if situations else 2
                if side in (0, 2):
                    fathers[top].append(nodes[bottom])
                if side in (1, 2):
                    children[bottom].append(nodes[top])
        grasps, gnodes = [], []
        for b, node in zip(boxes, nodes, strict=True):
            for _ in range(int(rng.integers(1, 3))):
                grasps.append([(b[0] + b[2]) / 2 + rng.normal(0, 3), (b[1] + b[3]) / 2
                               + rng.normal(0, 3), 24.0, 10.0, float(rng.uniform(-89, 90))])
                gnodes.append(node)
        s = scene(str(n), boxes, classes, nodes, fathers, children, grasps, gnodes)
        gt_rel = s[0].relations
        dboxes, dcls, dgr, src = [], [], [], []
        noise = 6.0 if situations else 1.5
        for j, b in enumerate(boxes):
            for _ in range(int(rng.integers(0, 3)) if situations else int(rng.random() < 0.85)):
                dboxes.append((np.asarray(b, float) + rng.normal(0, noise, 4)).tolist())
                dcls.append(classes[j] if rng.random() < 0.9 else int(rng.integers(1, 4)))
                g = np.array(grasps[gnodes.index(nodes[j])], float)
                g[:2] += rng.normal(0, 2, 2)
                g[4] += rng.choice([0.0, 5.0, 20.0, 45.0, 90.0])
                dgr.append(g)
                src.append(j)
        spare = list(cells[k:])
        wanted = [int(rng.integers(1, 4)) for _ in range(int(rng.integers(0, 3)))]
        if not situations:  # every class of the image gets a detection in the image
            wanted += sorted(set(classes) - set(dcls))
        for c in wanted:
            cell = spare.pop()
            x0, y0 = (cell % 4) * CELL + 20, (cell // 4) * CELL + 20
            dboxes.append([x0, y0, x0 + 50.0, y0 + 40.0])
            dcls.append(c)
            dgr.append(np.array([x0 + 25.0, y0 + 20.0, 24.0, 10.0, 0.0]))
            src.append(-1)
        d = len(dboxes)
        scores = rng.uniform(0.05, 1.0, d)
        pairs = []
        for a in range(d):
            for b in range(a + 1, d):
                if src[a] >= 0 and src[b] >= 0 and src[a] != src[b] and rng.random() < 0.8:
                    pairs.append((a, b, int(gt_rel[src[a], src[b]])))
                else:
                    pairs.append((a, b, int(rng.integers(3))))
        p = pred(dboxes, dcls, scores, dgr, pairs)
        scenes.append(s)
        preds[str(n)] = p
        images.append({"boxes": np.asarray(boxes, float), "classes": classes, "nodes": nodes,
                       "fathers": fathers, "children": children, "grasps": grasps,
                       "grasp_nodes": gnodes, "det_boxes": p.boxes, "det_classes": p.classes,
                       "det_scores": p.scores, "det_grasps": p.grasps,
                       "det_rel": np.asarray(p.relations)})
    return scenes, preds, images


def near_half_iou(scenes, preds):
    for s in scenes:
        p = preds[s[0].image_id]
        for q in BOTH:
            iou = box_iou(p.boxes, s[0].boxes, q)
            if np.any((iou > 0.4) & (iou < 0.6)):
                return True
    return False


def test_random_sets_without_the_five_situations_agree():
    rng = np.random.default_rng(31)
    trials = checked = 0
    seen = {"tp": 0, "fp": 0, "grasp_tp": 0, "det_tp": 0}
    while checked < 25:
        trials += 1
        assert trials < 500
        scenes, preds, _ = random_split(rng, 6, situations=False)
        recs = [s[0] for s in scenes]
        npos = [sum(int(np.sum(r.classes == c)) for r in recs) for c in (1, 2, 3)]
        if any(v % 5 == 0 and v > 0 for v in npos):  # recall k/npos could hit 0.3, 0.6, 0.7
            continue
        assert not near_half_iou(scenes, preds)
        checked += 1
        m = {q: run(scenes, preds, q) for q in BOTH}
        for key in ("det_map_voc07", "det_map_all_points", "map_with_grasp", "obj_recall",
                    "obj_precision", "image_acc", "rel_tp", "rel_fp", "num_classes_with_gt",
                    "num_classes_map_with_grasp"):
            assert m["ours"][key] == pytest.approx(m["authors"][key], abs=1e-9), key
        assert m["ours"]["image_acc_by_count"] == m["authors"]["image_acc_by_count"]
        assert m["ours"]["detection_outcomes"] == m["authors"]["detection_outcomes"]
        for name in CLASSES[1:]:
            o, a = m["ours"]["per_class"][name], m["authors"]["per_class"][name]
            for key in ("ap_voc07", "ap_all_points", "ap_with_grasp"):
                if o[key] is None:
                    assert a[key] is None, (name, key)
                else:
                    assert o[key] == pytest.approx(a[key], abs=1e-9), (name, key)
        seen["tp"] += m["ours"]["rel_tp"]
        seen["fp"] += m["ours"]["rel_fp"]
        seen["grasp_tp"] += sum(e["ap_with_grasp"] or 0 for e in m["ours"]["per_class"].values())
        seen["det_tp"] += sum(e["ap_all_points"] or 0 for e in m["ours"]["per_class"].values())
    # not degenerate: right and wrong pairs, and the grasp test passes and fails
    assert seen["tp"] > 50 and seen["fp"] > 50
    assert 0 < seen["grasp_tp"] < seen["det_tp"]


def test_authors_protocol_matches_an_independent_restatement_on_random_sets():
    rng = np.random.default_rng(34)
    differs = {"relations": 0, "map_with_grasp": 0, "det": 0}
    for trial in range(30):
        scenes, preds, images = random_split(rng, 5, situations=True)
        m = run(scenes, preds, "authors")
        o = run(scenes, preds, "ours")
        r = ref.evaluate(images, len(CLASSES))
        assert (m["rel_tp"], m["rel_fp"], m["rel_num_gt_pairs"]) == r["rel"], trial
        assert m["num_accurate_images"] == r["accurate"], trial
        grasp_aps = []
        for c, name in enumerate(CLASSES[1:], 1):
            e = m["per_class"][name]
            for key, want in zip(("ap_voc07", "ap_all_points", "ap_with_grasp"), r["per_class"][c],
                                 strict=True):
                if math.isnan(want):
                    assert e[key] is None, (trial, name, key)
                else:
                    assert e[key] == pytest.approx(100 * want, abs=1e-9), (trial, name, key)
            if not math.isnan(r["per_class"][c][2]):
                grasp_aps.append(100 * r["per_class"][c][2])
        assert m["map_with_grasp"] == pytest.approx(np.mean(grasp_aps) if grasp_aps else 0.0,
                                                    abs=1e-9)
        differs["relations"] += (o["rel_tp"], o["rel_fp"]) != (m["rel_tp"], m["rel_fp"])
        differs["map_with_grasp"] += abs(o["map_with_grasp"] - m["map_with_grasp"]) > 1e-9
        differs["det"] += abs(o["det_map_voc07"] - m["det_map_voc07"]) > 1e-9
    # the random sets do exercise the rules where the protocols differ
    assert min(differs.values()) >= 3, differs


# ---------------------------------------------------------------------------------------------
# Removing detections


def kept(p, keep):
    """``p`` with only the detections where ``keep`` is true (their pairs' labels kept)."""
    keep = np.asarray(keep, bool)
    rel = np.asarray(p.relations)[np.ix_(keep, keep)]
    return ImagePrediction(p.boxes[keep], p.classes[keep], p.scores[keep], p.grasps[keep], rel)


MAPS = ("map_with_grasp", "det_map_voc07", "det_map_all_points")


def test_every_detection_of_a_class_removed_gives_that_class_ap_0():
    # Image 0: a class-a object, detected with a right grasp. Image 1: a class-b object, detected
    # with a right grasp. Both classes AP 100 in every figure; then every b detection removed:
    # b has ground truth and no detection anywhere -> AP 0 in all three, in the mean (50), in
    # both protocols. (Before the authors' fix, their code stopped there; this package left b
    # out of the authors' mean, so removing b's detections kept mAP with grasp at 100.)
    box_a, box_b = [0, 0, 50, 50], [100, 100, 160, 150]
    scenes = [scene("0", [box_a], [1]), scene("1", [box_b], [2])]
    full = {"0": pred([box_a], [1], [0.9]), "1": pred([box_b], [2], [0.8])}
    without_b = {"0": full["0"], "1": kept(full["1"], [False])}
    images = [{"boxes": np.asarray([b], float), "classes": [c], "nodes": [1], "fathers": [[]],
               "children": [[]], "grasps": [[(b[0] + b[2]) / 2, (b[1] + b[3]) / 2, 20.0, 10.0,
                                              0.0]], "grasp_nodes": [1],
               "det_boxes": p.boxes, "det_classes": p.classes, "det_scores": p.scores,
               "det_grasps": p.grasps, "det_rel": np.asarray(p.relations)}
              for b, c, p in ((box_a, 1, without_b["0"]), (box_b, 2, without_b["1"]))]
    assert ref.ap_with_grasp(images, 2) == 0.0  # their fixed code
    assert math.isnan(ref.ap_with_grasp(images, 3))  # class c: no ground truth, no detection
    for q in BOTH:
        m_full, m = run(scenes, full, q), run(scenes, without_b, q)
        for key in MAPS:
            assert m_full[key] == pytest.approx(100.0), (q, key)
            assert m[key] == pytest.approx(50.0), (q, key)
        b = m["per_class"]["b"]
        assert (b["ap_with_grasp"], b["ap_voc07"], b["ap_all_points"]) == (0.0, 0.0, 0.0), q
        assert b["num_det"] == 0 and b["num_gt"] == 1
        assert m["num_classes_map_with_grasp"] == m["num_classes_with_gt"] == 2, q
        assert m["per_class"]["c"]["ap_with_grasp"] is None  # no ground truth: left out


def test_removing_every_detection_of_some_classes_never_raises_a_map():
    """Random sets (30% of the detections dropped at random, as a weaker model would miss
    them), then every detection of a random set of classes removed: no mAP of either protocol
    rises, and each removed class with ground truth has AP 0 in all three. (Removing single
    detections is another matter: dropping a false positive raises precision, in both
    protocols, and see the next test for the authors' counting.)"""
    rng = np.random.default_rng(38)
    lowered = {q: 0 for q in BOTH}
    for trial in range(40):
        scenes, preds, _ = random_split(rng, 5, situations=True)
        base = {k: kept(p, rng.random(p.num_detections) >= 0.3) for k, p in preds.items()}
        gone = [c for c in (1, 2, 3) if rng.random() < 0.4] or [int(rng.integers(1, 4))]
        fewer = {k: kept(p, ~np.isin(p.classes, gone)) for k, p in base.items()}
        for q in BOTH:
            before, after = run(scenes, base, q), run(scenes, fewer, q)
            for key in MAPS:
                assert after[key] <= before[key] + 1e-9, (trial, q, key, gone)
            lowered[q] += after["map_with_grasp"] < before["map_with_grasp"] - 1e-9
            for c in gone:
                e = after["per_class"][CLASSES[c]]
                if e["num_gt"]:
                    assert (e["ap_with_grasp"], e["ap_voc07"], e["ap_all_points"]) == (
                        0.0, 0.0, 0.0), (trial, q, c)
    assert min(lowered.values()) >= 10, lowered   # not degenerate: the removals do cost


def test_lower_scores_removed_never_raise_ours_maps_nor_the_authors_detection_map():
    """Every detection below a score threshold removed (a stricter detector): the ranked list
    of each class is cut after a rank, so no AP rises, except the authors' mAP with grasp,
    whose ground truth counts only in images still holding a detection of the class (hand
    case: image 1's only detection of class a is wrong; removing it takes image 1's object out
    of their count, and class a goes from AP 50 to 100, as their code computes it)."""
    rng = np.random.default_rng(40)
    for trial in range(20):
        scenes, preds, _ = random_split(rng, 5, situations=True)
        t = rng.uniform(0.2, 0.8)
        cut = {k: kept(p, p.scores >= t) for k, p in preds.items()}
        for q, keys in (("ours", MAPS), ("authors", MAPS[1:])):
            before, after = run(scenes, preds, q), run(scenes, cut, q)
            for key in keys:
                assert after[key] <= before[key] + 1e-9, (trial, q, key)
    box = [0, 0, 50, 50]
    scenes = [scene("0", [box], [1]), scene("1", [box], [1])]
    full = {"0": pred([box], [1], [0.9]), "1": pred([[200, 200, 260, 250]], [1], [0.1])}
    cut = {"0": full["0"], "1": kept(full["1"], [False])}
    a_full, a_cut = run(scenes, full, "authors"), run(scenes, cut, "authors")
    assert a_full["map_with_grasp"] == pytest.approx(50.0)
    assert a_cut["map_with_grasp"] == pytest.approx(100.0)
    assert run(scenes, cut, "ours")["map_with_grasp"] == pytest.approx(50.0)
