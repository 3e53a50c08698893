"""Detection AP (PASCAL VOC), mAP with grasp (paper Table I) and the main entry point.

Conventions (docs/metrics.md defines the metrics; boxes and grasps as in docs/conventions.md):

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
* ``reference_gt_counting=True`` (mAP with grasp only) reproduces the authors' code: a class's
  GT objects are counted only in images holding at least one detection of that class; a class
  that then has no counted GT (but GT somewhere) gets AP 0 and still enters the mean.

All reported metrics are in percent.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.evaluation.predictions import ImagePrediction
from mtgrasp_jax.evaluation.relations import (
    IOU_THRESHOLD,
    RELATION_SCORE_THRESHOLD,
    relation_metrics,
)
from mtgrasp_jax.geometry.boxes import pairwise_iou
from mtgrasp_jax.geometry.jaccard import grasp_is_correct


def ap_voc07(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC2007 11-point AP (fraction in [0, 1]) of a PR curve given per ranked detection."""
    recall = np.asarray(recall, np.float64)
    precision = np.asarray(precision, np.float64)
    total = 0.0
    for k in range(11):
        # recall >= k / 10, with a tolerance so that e.g. 3/10 counts for t = 0.3 (the devkit's
        # np.arange thresholds drop such points by float rounding)
        sel = recall >= k / 10.0 - 1e-12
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


def _match_class(records, predictions, cls, with_grasp):
    """TP flags (rank order) for one class, and per image the number of its GT objects."""
    dets = _class_detections(records, predictions, cls)
    gt_idx = [np.nonzero(np.asarray(r.classes) == cls)[0] for r in records]
    ious = {}
    matched = [np.zeros(len(g), bool) for g in gt_idx]
    tp = np.zeros(len(dets), bool)
    for k, (_, n, d) in enumerate(dets):
        g = gt_idx[n]
        if len(g) == 0:
            continue
        if n not in ious:
            p = predictions[records[n].image_id]
            ious[n] = pairwise_iou(p.boxes, np.asarray(records[n].boxes, np.float64)[g])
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
    return dets, tp, np.array([len(g) for g in gt_idx], np.int64)


def detection_metrics(records: Sequence[SceneRecord],
                      predictions: Mapping[str, ImagePrediction],
                      class_names: Sequence[str],
                      reference_gt_counting: bool = False) -> dict:
    """Detection mAP (VOC07 and all points) and mAP with grasp; see the module docstring.

    Returns ``{"det_map_voc07", "det_map_all_points", "map_with_grasp"}`` (percent) and
    ``"per_class"``: ``{name: {"num_gt", "num_det", "ap_voc07", "ap_all_points",
    "ap_with_grasp"}}`` (percent, ``None`` for a class without GT), for classes 1..C.
    """
    per_class = {}
    sums = {"ap_voc07": [], "ap_all_points": [], "ap_with_grasp": []}
    for cls in range(1, len(class_names)):
        dets, tp_det, gt_per_image = _match_class(records, predictions, cls, with_grasp=False)
        _, tp_grasp, _ = _match_class(records, predictions, cls, with_grasp=True)
        num_gt = int(gt_per_image.sum())
        entry = {"num_gt": num_gt, "num_det": len(dets),
                 "ap_voc07": None, "ap_all_points": None, "ap_with_grasp": None}
        if num_gt > 0:
            rec, prec = pr_curve(tp_det, num_gt)
            entry["ap_voc07"] = 100.0 * ap_voc07(rec, prec) if len(dets) else 0.0
            entry["ap_all_points"] = 100.0 * ap_all_points(rec, prec) if len(dets) else 0.0
            if reference_gt_counting:
                images = sorted({n for _, n, _ in dets})
                counted = int(gt_per_image[images].sum()) if images else 0
            else:
                counted = num_gt
            if counted > 0 and len(dets):
                rec, prec = pr_curve(tp_grasp, counted)
                entry["ap_with_grasp"] = 100.0 * ap_all_points(rec, prec)
            else:
                entry["ap_with_grasp"] = 0.0
            for key in sums:
                sums[key].append(entry[key])
        per_class[class_names[cls]] = entry
    mean = lambda v: float(np.mean(v)) if v else 0.0
    return {"det_map_voc07": mean(sums["ap_voc07"]),
            "det_map_all_points": mean(sums["ap_all_points"]),
            "map_with_grasp": mean(sums["ap_with_grasp"]),
            "num_classes_with_gt": len(sums["ap_voc07"]),
            "per_class": per_class}


def evaluate_predictions(records: Sequence[SceneRecord],
                         predictions: Mapping[str, ImagePrediction],
                         class_names: Sequence[str],
                         relation_score_threshold: float = RELATION_SCORE_THRESHOLD,
                         reference_gt_counting: bool = False) -> dict:
    """Every metric of docs/metrics.md except speed, on ``records`` (one split).

    Args:
      records: the split's GT. predictions: ``{image_id: ImagePrediction}``; an image of the
        split without an entry has no detections; entries for other ids are an error
        (``ValueError``). class_names: index 0 background.
      relation_score_threshold: relationship metrics use detections with score strictly above.
      reference_gt_counting: mAP with grasp counts GT as the authors' code (module docstring).
    Returns:
      A JSON-ready dict, percentages: ``det_map_voc07``, ``det_map_all_points``,
      ``map_with_grasp``, ``obj_recall``, ``obj_precision``, ``image_acc``,
      ``image_acc_by_count`` (``{"N": [correct, total]}``, see ``relations.py``), the pair
      counts ``rel_tp``, ``rel_fp``, ``rel_num_gt_pairs``, ``num_images``, ``num_classes_with_gt``,
      ``per_class``, ``settings`` and ``detection_outcomes`` (why images fail Image Acc.,
      ``relations.relation_metrics``; ``missed_by_class`` keyed by class name).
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
    det = detection_metrics(records, predictions, class_names, reference_gt_counting)
    rel = relation_metrics(records, predictions, relation_score_threshold)
    outcomes = rel["detection_outcomes"]
    outcomes["missed_by_class"] = {class_names[int(c)]: v
                                   for c, v in outcomes["missed_by_class"].items()}
    out = {
        "det_map_voc07": det["det_map_voc07"],
        "det_map_all_points": det["det_map_all_points"],
        "map_with_grasp": det["map_with_grasp"],
        **rel,
        "num_images": len(records),
        "num_classes_with_gt": det["num_classes_with_gt"],
        "per_class": det["per_class"],
        "settings": {"iou_threshold": IOU_THRESHOLD,
                     "relation_score_threshold": float(relation_score_threshold),
                     "reference_gt_counting": bool(reference_gt_counting)},
    }
    return out
