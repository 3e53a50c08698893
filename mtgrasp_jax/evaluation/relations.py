"""Relationship metrics (paper Table II): Obj. Rec., Obj. Prec., Image Acc.

Per image (docs/metrics.md), under ``protocol="ours"``:

1. keep the detections with score strictly above ``score_threshold``;
2. visit them by score, descending (stable: ties keep detection order); each takes the unmatched
   same-class GT object with the highest IoU, if that IoU is > 0.5 (one-to-one matching);
3. for every unordered pair {a, b} of kept detections: TP if both are matched and the predicted
   label of the ordered pair (a, b) equals the GT label of the ordered pair (matched(a),
   matched(b)); else FP. Both matrices are mirrored, so the direction chosen does not matter;
4. ``n_gt = N (N - 1) / 2`` for N GT objects.

Over the split: ``obj_recall = sum tp / sum n_gt``, ``obj_precision = sum tp / sum (tp + fp)``,
``image_acc`` = share of images with ``fp == 0 and tp == n_gt``. Undefined ratios (a zero
denominator: no GT pairs at all, no detected pairs at all, no images) are reported as 0.0.
All in percent.

Consequences worth knowing: an image with fewer than two kept detections has tp = fp = 0, so
it is accurate only if it has fewer than two GT objects; an image with a single GT object is
accurate exactly when fewer than two detections are kept.

``image_acc_by_count``: ``{"N": [correct, total]}`` keyed by the exact number N of GT objects
(a decimal string), for every N that occurs in the split, plus always "2", "3", "4" and "5" (the
paper's columns, ``[0, 0]`` when absent); keys sorted numerically.

``protocol="authors"`` (``protocol.py``; the authors' ``do_rel_single_image_eval``) changes
three things: the kept detections are visited in the order their network emits them (class
index ascending, then score descending; ties keep the detection order) for both the matching
and the pairs; the matching's IoU adds 1 to widths and heights (``protocol.box_iou``); and the
ground-truth label of a pair (a, b), a before b in that order, is read from matched(a)'s own
father/children lists only (``annotated_relations.py``), so a relation annotated on one side
reads as NONE when the object that does not list the other comes first. (The matching pairs
same-class boxes only, so the class-first order gives each detection the GT that score order
gives it; the matching differs only through the IoU, and through ties: of two free GTs at the
same IoU, theirs takes the later one.)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.evaluation.annotated_relations import read_one_sided
from mtgrasp_jax.evaluation.predictions import ImagePrediction
from mtgrasp_jax.evaluation.protocol import AUTHORS, OURS, box_iou, check_protocol
from mtgrasp_jax.geometry.matching import greedy_one_to_one_match
from mtgrasp_jax.labels import NONE

IOU_THRESHOLD = 0.5  # a detection matches a GT box of its class at IoU strictly above this
RELATION_SCORE_THRESHOLD = 0.5  # relations are scored on detections with score above this
PAPER_COUNTS = (2, 3, 4, 5)


def match_detections(pred_boxes, pred_classes, gt_boxes, gt_classes,
                     iou_threshold: float = IOU_THRESHOLD, protocol: str = OURS) -> np.ndarray:
    """The protocol's matching: greedy one-to-one in the given detection order
    (``geometry.matching.greedy_one_to_one_match``) on the IoU of ``protocol.box_iou``.

    Each detection in turn takes the not-yet-matched GT of its class with the highest IoU,
    when that IoU is > ``iou_threshold``; of GTs with equal IoU the first takes it under
    ``"ours"``, the last under ``"authors"`` (their reversed ascending sort). Returns (D,)
    int64: the GT index, or -1.
    """
    pred_boxes = np.asarray(pred_boxes, np.float64).reshape(-1, 4)
    gt_boxes = np.asarray(gt_boxes, np.float64).reshape(-1, 4)
    pred_classes = np.asarray(pred_classes).reshape(-1)
    gt_classes = np.asarray(gt_classes).reshape(-1)
    if len(pred_boxes) == 0 or len(gt_boxes) == 0:
        return np.full(len(pred_boxes), -1, np.int64)
    ties = "last" if check_protocol(protocol) == AUTHORS else "first"
    return greedy_one_to_one_match(box_iou(pred_boxes, gt_boxes, protocol), pred_classes,
                                   gt_classes, iou_threshold=iou_threshold,
                                   ties=ties).astype(np.int64)


def kept_and_matched(record: SceneRecord, prediction: ImagePrediction | None,
                     score_threshold: float = RELATION_SCORE_THRESHOLD, protocol: str = OURS
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Steps 1-2 of the module docstring: the kept detections (indices into the prediction,
    by score; by class, then score, under ``"authors"``) and the GT index each matched (-1:
    none), both (K,) int64."""
    if prediction is None or prediction.num_detections == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    keep = np.nonzero(prediction.scores > score_threshold)[0]
    if check_protocol(protocol) == AUTHORS:
        keep = keep[np.lexsort((-prediction.scores[keep], prediction.classes[keep]))]
    else:
        keep = keep[np.argsort(-prediction.scores[keep], kind="stable")]
    match = match_detections(prediction.boxes[keep], prediction.classes[keep],
                             record.boxes, record.classes, protocol=protocol)
    return keep.astype(np.int64), match


def image_relation_counts(record: SceneRecord, prediction: ImagePrediction | None,
                          score_threshold: float = RELATION_SCORE_THRESHOLD,
                          protocol: str = OURS, gt_relations=None) -> tuple[int, int, int]:
    """``(tp, fp, n_gt)`` of one image (module docstring).

    ``gt_relations``: the (N, N) GT label matrix to read, by default ``record.relations``
    under ``"ours"`` and :func:`annotated_relations.one_sided_relations` under ``"authors"``.
    """
    if gt_relations is None:
        gt_relations = _gt_matrices([record], protocol, None)[record.image_id]
    keep, match = kept_and_matched(record, prediction, score_threshold, protocol)
    return _pair_counts(record, prediction, keep, match, gt_relations)


def _gt_matrices(records, protocol, one_sided) -> dict:
    """The GT label matrix each image's pairs are read from (module docstring)."""
    if check_protocol(protocol) == OURS:
        return {r.image_id: r.relations for r in records}
    return dict(one_sided) if one_sided is not None else read_one_sided(records)


def _pair_counts(record, prediction, keep, match, gt_rel) -> tuple[int, int, int]:
    """``image_relation_counts`` from the output of ``kept_and_matched``: every pair (a, b) of
    kept detections, a before b, read as ``gt_rel[match[a], match[b]]``."""
    n = record.num_objects
    n_gt = n * (n - 1) // 2
    if len(keep) < 2:
        return 0, 0, n_gt
    gt_rel = np.asarray(gt_rel)
    if gt_rel.shape != (n, n):
        raise ValueError(f"image {record.image_id}: GT relations of shape {gt_rel.shape} for "
                         f"{n} objects")
    a, b = np.triu_indices(len(keep), 1)
    ma, mb = match[a], match[b]
    both = (ma >= 0) & (mb >= 0)
    right = both & (prediction.relations[keep[a], keep[b]]
                    == gt_rel[np.maximum(ma, 0), np.maximum(mb, 0)])
    tp = int(np.count_nonzero(right))
    return tp, len(a) - tp, n_gt


def detection_outcome(record: SceneRecord, prediction: ImagePrediction | None,
                      score_threshold: float = RELATION_SCORE_THRESHOLD, protocol: str = OURS
                      ) -> tuple[np.ndarray, int]:
    """Why an image can fail Image Acc. before any relation is looked at: the GT objects no
    kept detection matched ((M,) int64 indices) and the number of kept detections that matched
    no GT (a wrong class, a poor box, or a duplicate)."""
    return _outcome(record, kept_and_matched(record, prediction, score_threshold, protocol)[1])


def _outcome(record, match) -> tuple[np.ndarray, int]:
    """``detection_outcome`` from the matches of ``kept_and_matched``."""
    missed = np.setdiff1d(np.arange(record.num_objects), match[match >= 0])
    return missed.astype(np.int64), int(np.count_nonzero(match < 0))


def relation_metrics(records: Sequence[SceneRecord],
                     predictions: Mapping[str, ImagePrediction],
                     score_threshold: float = RELATION_SCORE_THRESHOLD, protocol: str = OURS,
                     one_sided: Mapping[str, np.ndarray] | None = None) -> dict:
    """Split-level relationship metrics under ``protocol`` (module docstring).

    ``one_sided``: under ``"authors"``, ``{image_id: (N, N) one-sided GT matrix}``
    (``annotated_relations.read_one_sided``, which is called when it is None).

    Returns ``obj_recall``, ``obj_precision``, ``image_acc`` (percent), ``image_acc_by_count``,
    the raw sums ``rel_tp``, ``rel_fp``, ``rel_num_gt_pairs``, ``num_accurate_images``, and
    the diagnostic ``detection_outcomes`` (:func:`detection_outcome` per image, counted):
    ``{"exact": images whose kept detections match exactly their objects,
    "exact_relations_right": those of them with every pair right too, "missed_only",
    "extra_only", "missed_and_extra": image counts, "missed_by_class": {class id (str):
    [missed, total] GT objects}}``.
    """
    tp_sum = fp_sum = gt_sum = accurate = 0
    by_count: dict[int, list[int]] = {c: [0, 0] for c in PAPER_COUNTS}
    outcomes = dict(exact=0, exact_relations_right=0, missed_only=0, extra_only=0,
                    missed_and_extra=0)
    missed_by_class: dict[int, list[int]] = {}
    gt_rel = _gt_matrices(records, protocol, one_sided)
    for rec in records:
        pred = predictions.get(rec.image_id)
        keep, match = kept_and_matched(rec, pred, score_threshold, protocol)  # once per image
        tp, fp, n_gt = _pair_counts(rec, pred, keep, match, gt_rel[rec.image_id])
        ok = fp == 0 and tp == n_gt
        missed, extra = _outcome(rec, match)
        kind = ("exact" if not len(missed) and not extra else "missed_only" if not extra
                else "extra_only" if not len(missed) else "missed_and_extra")
        outcomes[kind] += 1
        outcomes["exact_relations_right"] += int(kind == "exact" and ok)
        for k, c in enumerate(np.asarray(rec.classes).tolist()):
            slot = missed_by_class.setdefault(int(c), [0, 0])
            slot[0] += int(k in missed)
            slot[1] += 1
        tp_sum += tp
        fp_sum += fp
        gt_sum += n_gt
        accurate += ok
        slot = by_count.setdefault(rec.num_objects, [0, 0])
        slot[0] += int(ok)
        slot[1] += 1
    ratio = lambda a, b: 100.0 * a / b if b > 0 else 0.0
    return {
        "obj_recall": ratio(tp_sum, gt_sum),
        "obj_precision": ratio(tp_sum, tp_sum + fp_sum),
        "image_acc": ratio(accurate, len(records)),
        "image_acc_by_count": {str(c): by_count[c] for c in sorted(by_count)},
        "rel_tp": tp_sum,
        "rel_fp": fp_sum,
        "rel_num_gt_pairs": gt_sum,
        "num_accurate_images": accurate,
        "detection_outcomes": {**outcomes, "missed_by_class": {
            str(c): missed_by_class[c] for c in sorted(missed_by_class)}},
    }


def gt_box_relation_scores(records: Sequence[SceneRecord],
                           relations: Mapping[str, np.ndarray]) -> dict:
    """The relation head alone: its labels for the ground-truth boxes, against the GT.

    A diagnostic beside Table II (which needs the detector too). ``relations[image_id]`` is the
    (N, N) label matrix the model gives the image's N GT boxes (mirrored, as
    ``runtime.prediction.relation_matrix`` makes it); an image missing from the mapping has no
    pair right. Over all unordered GT pairs {i, j}:

    * ``pair_acc``: share of pairs whose label is right;
    * ``on_top_acc``: among the pairs with a relation (PARENT or CHILD), share labelled with
      the right direction (which object lies on top);
    * ``image_acc``: share of images (with >= 2 objects) whose pairs are all right;
    * ``confusion``: 3x3 counts, rows GT label, columns predicted (PARENT, CHILD, NONE) of the
      pair (i, j), i < j;
    * ``num_pairs``, ``num_images``.

    Percentages; a zero denominator gives 0.0.
    """
    conf = np.zeros((3, 3), np.int64)
    right_images = images = total = related = 0
    for rec in records:
        n = rec.num_objects
        if n < 2:
            continue
        images += 1
        i, j = np.triu_indices(n, 1)
        gt = np.asarray(rec.relations)[i, j]
        total += len(gt)
        related += int(np.sum(gt != NONE))
        pred = relations.get(rec.image_id)
        if pred is None:  # no pair right
            continue
        got = np.asarray(pred)[i, j]
        np.add.at(conf, (gt, got), 1)
        right_images += bool(np.all(gt == got))
    ratio = lambda a, b: 100.0 * a / b if b > 0 else 0.0  # noqa: E731
    return {
        "pair_acc": ratio(int(np.trace(conf)), total),
        "on_top_acc": ratio(int(conf[0, 0] + conf[1, 1]), int(related)),
        "image_acc": ratio(right_images, images),
        "confusion": conf.tolist(),
        "num_pairs": int(total),
        "num_images": images,
    }
