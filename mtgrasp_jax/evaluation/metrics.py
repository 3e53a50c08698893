"""Detection AP (PASCAL VOC), mAP with grasp (paper Table I) and the main entry point.

Conventions of ``protocol="ours"`` (docs/metrics.md defines the metrics; boxes and grasps as in
docs/conventions.md; ``protocol="authors"`` below):

* Boxes are x1y1x2y2 0-based continuous pixels; IoU is ``geometry/boxes.pairwise_iou`` (no
  "+1" in widths, unlike the VOC devkit). A match needs IoU **strictly greater** than 0.5.
* No difficult flags: every GT object counts.
* Detections are pooled per class over all images and sorted by score, descending; ties keep
  the order (image order of ``records``, then detection order within the image) -- a stable
  sort.
* **Detection AP** follows the VOC devkit: a detection is tested against the same-class GT of
  its image with the highest IoU; IoU > 0.5 and that GT not yet matched -> TP (the GT is
  consumed); otherwise FP (so a duplicate is FP even if another, lower-IoU GT is free).
* **mAP with grasp**: a detection is tested against the same-class GTs of its image that are
  not yet matched and have IoU > 0.5, in order of decreasing IoU; the first one for which the
  detection's grasp is correct (``geometry/jaccard.grasp_is_correct`` against that GT object's
  grasps) is consumed and the detection is TP; if none passes the detection is FP and no GT is
  consumed (a box hit with a wrong grasp leaves the GT to a later detection).
* AP: ``voc07`` = 11-point interpolated (mean over recall thresholds 0, 0.1, ..., 1 of the max
  precision at recall >= t); ``all_points`` = area under the monotone precision envelope (VOC
  2010+). mAP with grasp uses all points.
* Per class: a class with GT but no (true) detections has AP 0. The mean is over the classes
  that have at least one GT object in the evaluated records; classes without GT get AP
  ``None`` and are left out of the mean.

``protocol="authors"`` (``protocol.py``; their ``evaluate_multigrasp_MRFPPI`` and
``voc_eval``) differs in four rules here:

* IoU with "+1" widths and heights (``protocol.box_iou``), in both mAPs;
* VOC07 thresholds ``np.arange(0, 1.1, 0.1)`` without tolerance (``protocol.voc07_thresholds``);
* mAP with grasp, matching: per image, the GT objects of the class in annotation order each
  take the first detection, in score order, not yet assigned, with IoU > 0.5 and a correct
  grasp (instead of each detection taking a GT);
* mAP with grasp, counting: a class's GT objects count only in images holding at least one
  detection of that class; a class with detections whose counted GT is zero has recall
  0 / 0 = NaN there, so its AP with grasp is ``None`` here and it is left out of the mean. A
  class with GT and no detection in any image has AP 0 and enters the mean, as in their fixed
  code (their ``pytorch1.0`` branch, commit 498ee2e: an empty (0, 6) array of detections, whose
  PR curve has no point, gives AP 0; at a2f7b43 their code stops with an error there).

Ties in score keep the image order, then the detection order, in both protocols (their code
leaves them to NumPy's unstable sort).

All reported metrics are in percent.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.evaluation.annotated_relations import read_one_sided
from mtgrasp_jax.evaluation.predictions import ImagePrediction
from mtgrasp_jax.evaluation.protocol import AUTHORS, OURS, box_iou, check_protocol, voc07_thresholds
from mtgrasp_jax.evaluation.relations import (
    IOU_THRESHOLD,
    RELATION_SCORE_THRESHOLD,
    relation_metrics,
)
from mtgrasp_jax.geometry.jaccard import grasp_is_correct


def ap_voc07(recall: np.ndarray, precision: np.ndarray, protocol: str = OURS) -> float:
    """VOC2007 11-point AP (fraction in [0, 1]) of a PR curve given per ranked detection.

    The thresholds are ``protocol.voc07_thresholds(protocol)``: under ``"ours"`` a recall of
    exactly 3/10 counts for t = 0.3; under ``"authors"`` it does not (float rounding).
    """
    recall = np.asarray(recall, np.float64)
    precision = np.asarray(precision, np.float64)
    total = 0.0
    for t in voc07_thresholds(protocol):
        sel = recall >= t
        total += float(precision[sel].max()) if np.any(sel) else 0.0
    return total / 11.0


def ap_all_points(recall: np.ndarray, precision: np.ndarray) -> float:
    """All-points AP (fraction): area under the monotone (right-to-left max) precision envelope."""
    mrec = np.concatenate([[0.0], np.asarray(recall, np.float64), [1.0]])
    mpre = np.concatenate([[0.0], np.asarray(precision, np.float64), [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def pr_curve(tp: np.ndarray, num_gt: int) -> tuple[np.ndarray, np.ndarray]:
    """Recall and precision after each ranked detection, from the TP flags in rank order."""
    tp = np.asarray(tp, np.float64)
    ctp = np.cumsum(tp)
    cfp = np.cumsum(1.0 - tp)
    recall = ctp / num_gt if num_gt > 0 else np.zeros_like(ctp)
    precision = ctp / np.maximum(ctp + cfp, np.finfo(np.float64).eps)
    return recall, precision


def _class_detections(records, predictions, cls):
    """Pooled detections of one class: list of (score, image index, detection index), ranked."""
    items = []
    for n, rec in enumerate(records):
        p = predictions.get(rec.image_id)
        if p is None:
            continue
        for d in np.nonzero(p.classes == cls)[0]:
            items.append((float(p.scores[d]), n, int(d)))
    order = sorted(range(len(items)), key=lambda k: -items[k][0])  # stable
    return [items[k] for k in order]


def _grasp_flags_gt_order(records, predictions, dets, gt_idx):
    """The authors' mAP-with-grasp matching (module docstring): TP flags in rank order."""
    tp = np.zeros(len(dets), bool)
    ranks_of_image: dict[int, list[int]] = {}
    for k, (_, n, _) in enumerate(dets):  # rank order = score order within each image
        ranks_of_image.setdefault(n, []).append(k)
    for n, ranks in ranks_of_image.items():
        g = gt_idx[n]
        if len(g) == 0:
            continue
        rec = records[n]
        p = predictions[rec.image_id]
        dets_n = [dets[k][2] for k in ranks]
        iou = box_iou(np.asarray(rec.boxes, np.float64)[g], p.boxes[dets_n], AUTHORS)
        owner = np.asarray(rec.grasp_owner)
        gt_grasps = np.asarray(rec.grasps, np.float64)
        for i, obj in enumerate(g):  # annotation order
            gts = gt_grasps[owner == obj]
            for c, k in enumerate(ranks):
                if tp[k] or not iou[i, c] > IOU_THRESHOLD:
                    continue
                grasp = p.grasps[dets_n[c]]
                if np.all(np.isfinite(grasp)) and grasp_is_correct(grasp, gts):
                    tp[k] = True
                    break
    return tp


def _match_class(records, predictions, cls, with_grasp, protocol=OURS):
    """TP flags (rank order) for one class, and per image the number of its GT objects."""
    dets = _class_detections(records, predictions, cls)
    gt_idx = [np.nonzero(np.asarray(r.classes) == cls)[0] for r in records]
    counts = np.array([len(g) for g in gt_idx], np.int64)
    if with_grasp and protocol == AUTHORS:
        return dets, _grasp_flags_gt_order(records, predictions, dets, gt_idx), counts
    ious = {}
    matched = [np.zeros(len(g), bool) for g in gt_idx]
    tp = np.zeros(len(dets), bool)
    for k, (_, n, d) in enumerate(dets):
        g = gt_idx[n]
        if len(g) == 0:
            continue
        if n not in ious:
            p = predictions[records[n].image_id]
            ious[n] = box_iou(p.boxes, np.asarray(records[n].boxes, np.float64)[g], protocol)
        iou = ious[n][d]
        if not with_grasp:
            j = int(np.argmax(iou))
            if iou[j] > IOU_THRESHOLD and not matched[n][j]:
                matched[n][j] = tp[k] = True
            continue
        rec = records[n]
        grasp = predictions[rec.image_id].grasps[d]
        if not np.all(np.isfinite(grasp)):
            continue
        cand = [j for j in np.argsort(-iou, kind="stable")
                if iou[j] > IOU_THRESHOLD and not matched[n][j]]
        owner = np.asarray(rec.grasp_owner)
        for j in cand:
            gts = np.asarray(rec.grasps, np.float64)[owner == g[j]]
            if grasp_is_correct(grasp, gts):
                matched[n][j] = tp[k] = True
                break
    return dets, tp, counts


def detection_metrics(records: Sequence[SceneRecord],
                      predictions: Mapping[str, ImagePrediction],
                      class_names: Sequence[str], protocol: str = OURS) -> dict:
    """Detection mAP (VOC07 and all points) and mAP with grasp; see the module docstring.

    Returns ``{"det_map_voc07", "det_map_all_points", "map_with_grasp"}`` (percent),
    ``"num_classes_with_gt"``, ``"num_classes_map_with_grasp"`` (the classes in that mean) and
    ``"per_class"``: ``{name: {"num_gt", "num_det", "num_gt_counted", "ap_voc07",
    "ap_all_points", "ap_with_grasp"}}`` for classes 1..C (percent; ``None`` for a class left
    out of the mean: without GT, or under ``"authors"`` without counted GT;
    ``num_gt_counted`` is the denominator of the recall of mAP with grasp). A class with GT
    and no detection has AP 0 in all three, under both protocols.
    """
    authors = check_protocol(protocol) == AUTHORS
    per_class = {}
    sums = {"ap_voc07": [], "ap_all_points": [], "ap_with_grasp": []}
    for cls in range(1, len(class_names)):
        dets, tp_det, gt_per_image = _match_class(records, predictions, cls, False, protocol)
        _, tp_grasp, _ = _match_class(records, predictions, cls, True, protocol)
        num_gt = int(gt_per_image.sum())
        if authors:  # only the images holding a detection of the class
            counted = int(gt_per_image[sorted({n for _, n, _ in dets})].sum()) if dets else 0
        else:
            counted = num_gt
        entry = {"num_gt": num_gt, "num_det": len(dets), "num_gt_counted": counted,
                 "ap_voc07": None, "ap_all_points": None, "ap_with_grasp": None}
        if num_gt > 0:
            rec, prec = pr_curve(tp_det, num_gt)
            entry["ap_voc07"] = 100.0 * ap_voc07(rec, prec, protocol) if len(dets) else 0.0
            entry["ap_all_points"] = 100.0 * ap_all_points(rec, prec) if len(dets) else 0.0
            sums["ap_voc07"].append(entry["ap_voc07"])
            sums["ap_all_points"].append(entry["ap_all_points"])
        if not dets:  # GT but no detection anywhere: AP 0 in both protocols
            entry["ap_with_grasp"] = 0.0 if num_gt > 0 else None
        elif counted > 0:
            rec, prec = pr_curve(tp_grasp, counted)
            entry["ap_with_grasp"] = 100.0 * ap_all_points(rec, prec)
        if entry["ap_with_grasp"] is not None:
            sums["ap_with_grasp"].append(entry["ap_with_grasp"])
        per_class[class_names[cls]] = entry
    mean = lambda v: float(np.mean(v)) if v else 0.0
    return {"det_map_voc07": mean(sums["ap_voc07"]),
            "det_map_all_points": mean(sums["ap_all_points"]),
            "map_with_grasp": mean(sums["ap_with_grasp"]),
            "num_classes_with_gt": len(sums["ap_voc07"]),
            "num_classes_map_with_grasp": len(sums["ap_with_grasp"]),
            "per_class": per_class}


def evaluate_predictions(records: Sequence[SceneRecord],
                         predictions: Mapping[str, ImagePrediction],
                         class_names: Sequence[str],
                         relation_score_threshold: float = RELATION_SCORE_THRESHOLD,
                         protocol: str = OURS,
                         one_sided: Mapping[str, np.ndarray] | None = None) -> dict:
    """Every metric of docs/metrics.md except speed, on ``records`` (one split).

    Args:
      records: the split's GT. predictions: ``{image_id: ImagePrediction}``; an image of the
        split without an entry has no detections; entries for other ids are an error
        (``ValueError``). class_names: index 0 background.
      relation_score_threshold: relationship metrics use detections with score strictly above.
      protocol: ``"ours"`` or ``"authors"`` (``protocol.py``; docs/metrics.md#protocols).
      one_sided: under ``"authors"``, the one-sided GT relation matrices by image id
        (``annotated_relations.read_one_sided``; read from the records' annotations if None).
    Returns:
      A JSON-ready dict: ``protocol``, and in percent ``det_map_voc07``, ``det_map_all_points``,
      ``map_with_grasp``, ``obj_recall``, ``obj_precision``, ``image_acc``,
      ``image_acc_by_count`` (``{"N": [correct, total]}``, see ``relations.py``), the pair
      counts ``rel_tp``, ``rel_fp``, ``rel_num_gt_pairs``, ``num_images``,
      ``num_classes_with_gt``, ``num_classes_map_with_grasp``, ``per_class``, ``settings`` and
      ``detection_outcomes`` (why images fail Image Acc., ``relations.relation_metrics``;
      ``missed_by_class`` keyed by class name).
    """
    ids = [r.image_id for r in records]
    if len(set(ids)) != len(ids):
        raise ValueError("evaluate_predictions: duplicate image ids in records")
    extra = sorted(set(predictions) - set(ids))
    if extra:
        raise ValueError(f"evaluate_predictions: image {extra[0]} is not in the evaluated split "
                         f"({len(extra)} such ids)")
    for image_id, p in predictions.items():
        if np.any((p.classes < 1) | (p.classes >= len(class_names))):
            raise ValueError(f"evaluate_predictions: image {image_id}: class id out of range")
    if check_protocol(protocol) == AUTHORS and one_sided is None:  # before the slow part
        one_sided = read_one_sided(records)
    det = detection_metrics(records, predictions, class_names, protocol)
    rel = relation_metrics(records, predictions, relation_score_threshold, protocol, one_sided)
    outcomes = rel["detection_outcomes"]
    outcomes["missed_by_class"] = {class_names[int(c)]: v
                                   for c, v in outcomes["missed_by_class"].items()}
    out = {
        "protocol": protocol,
        "det_map_voc07": det["det_map_voc07"],
        "det_map_all_points": det["det_map_all_points"],
        "map_with_grasp": det["map_with_grasp"],
        **rel,
        "num_images": len(records),
        "num_classes_with_gt": det["num_classes_with_gt"],
        "num_classes_map_with_grasp": det["num_classes_map_with_grasp"],
        "per_class": det["per_class"],
        "settings": {"iou_threshold": IOU_THRESHOLD,
                     "relation_score_threshold": float(relation_score_threshold)},
    }
    return out
