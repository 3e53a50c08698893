"""An independent NumPy re-statement of the authors' VMRD evaluation, for the tests.

Written from the rules of their ``datasets/vmrd.py`` (``do_rel_single_image_eval``,
``evaluate_relationships``, ``evaluate_multigrasp_MRFPPI``) and ``datasets/voc_eval.py`` at
a2f7b43, as plain loops over scalars, sharing no code with ``mtgrasp_jax.evaluation``: "+1"
box IoU, ground-truth relations from the first object's own lists over pairs in the network's
emission order, mAP with grasp by GT in annotation order with GT counted only in images with
a detection of the class, 11-point thresholds ``np.arange(0, 1.1, 0.1)``. Where their code
divides by zero, this returns NaN. A class with ground truth and no detection in any image
stops their mAP with grasp at a2f7b43 (``np.concatenate`` of an empty list); this follows their
own fix of that crash instead (their ``pytorch1.0`` branch, commit 498ee2e,
``datasets/vmrd.py``: an empty ``(0, 6)`` array in place of the concatenation, which gives AP 0).

Inputs: ``images``, a list of dicts with the GT (``boxes`` (N, 4), ``classes`` (N,), ``nodes``
(N,), ``fathers`` / ``children`` (lists of node-id lists), ``grasps`` (G, 5) ``(cx, cy, w, h,
theta)`` and ``grasp_nodes`` (G,)) and the predictions (``det_boxes``, ``det_classes``,
``det_scores``, ``det_grasps`` (D, 5), NaN for none, ``det_rel`` the dense (D, D) label matrix
with PARENT 0, CHILD 1, NONE 2).
"""

import math

import numpy as np
from shapely.geometry import Polygon

PARENT, CHILD, NONE = 0, 1, 2


def iou_plus_one(a, b):
    iw = max(min(a[2], b[2]) - max(a[0], b[0]) + 1.0, 0.0)
    ih = max(min(a[3], b[3]) - max(a[1], b[1]) + 1.0, 0.0)
    inter = iw * ih
    union = ((a[2] - a[0] + 1.0) * (a[3] - a[1] + 1.0)
             + (b[2] - b[0] + 1.0) * (b[3] - b[1] + 1.0) - inter)
    return inter / union


def _polygon(g):
    cx, cy, w, h, t = (float(v) for v in g)
    c, s = math.cos(math.radians(t)), math.sin(math.radians(t))
    return Polygon([(cx + su * c * w / 2 - sv * s * h / 2, cy + su * s * w / 2 + sv * c * h / 2)
                    for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def grasp_ok(det, gt):
    """Their test: |dtheta| mod 180 below 30 or above 150, and Jaccard above 0.25."""
    if not np.all(np.isfinite(det)):
        return False
    inter = _polygon(det).intersection(_polygon(gt)).area
    jac = inter / (det[2] * det[3] + gt[2] * gt[3] - inter)
    ang = abs(det[4] - gt[4]) % 180
    return jac > 0.25 and (ang < 30 or ang > 150)


def voc_ap(rec, prec, use_07):
    rec, prec = np.asarray(rec, float), np.asarray(prec, float)
    if use_07:
        ap = 0.0
        for t in np.arange(0.0, 1.1, 0.1):
            p = 0.0 if np.sum(rec >= t) == 0 else np.max(prec[rec >= t])
            ap += p / 11.0
        return ap
    mrec = np.concatenate(([0.0], rec, [1.0]))
    mpre = np.concatenate(([0.0], prec, [0.0]))
    for i in range(mpre.size - 1, 0, -1):
        mpre[i - 1] = max(mpre[i - 1], mpre[i])
    idx = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def _pooled(images, cls):
    """(score, image, detection) of one class over the split, by score descending."""
    out = [(float(im["det_scores"][d]), n, d) for n, im in enumerate(images)
           for d in range(len(im["det_scores"])) if im["det_classes"][d] == cls]
    return sorted(out, key=lambda t: -t[0])


def voc_eval(images, cls):
    """(AP VOC07, AP all points) of one class, as fractions; NaN without GT."""
    npos = sum(int(np.sum(np.asarray(im["classes"]) == cls)) for im in images)
    used = set()
    tp, fp = [], []
    for _, n, d in _pooled(images, cls):
        im = images[n]
        gts = [j for j in range(len(im["classes"])) if im["classes"][j] == cls]
        ovmax, jmax = -np.inf, None
        for j in gts:
            o = iou_plus_one(im["det_boxes"][d], im["boxes"][j])
            if o > ovmax:
                ovmax, jmax = o, j
        hit = ovmax > 0.5 and (n, jmax) not in used
        if hit:
            used.add((n, jmax))
        tp.append(float(hit))
        fp.append(float(not hit))
    if npos == 0:
        return math.nan, math.nan
    ctp, cfp = np.cumsum(tp), np.cumsum(fp)
    rec = ctp / float(npos)
    prec = ctp / np.maximum(ctp + cfp, np.finfo(np.float64).eps)
    return voc_ap(rec, prec, True), voc_ap(rec, prec, False)


def ap_with_grasp(images, cls):
    """AP with grasp of one class (fraction): 0 without any detection (their fix), NaN where
    their recall is 0 / 0 (detections, but no ground truth in the images holding them)."""
    flags = {}
    gt_count = 0
    for n, im in enumerate(images):
        mine = [d for d in range(len(im["det_scores"])) if im["det_classes"][d] == cls]
        if not mine:
            continue
        objs = [j for j in range(len(im["classes"])) if im["classes"][j] == cls]
        for d in mine:
            flags[(n, d)] = 0
        if not objs:
            continue
        gt_count += len(objs)
        order = sorted(mine, key=lambda d: -im["det_scores"][d])
        for j in objs:  # annotation order
            node = im["nodes"][j]
            gts = [g for g, k in zip(im["grasps"], im["grasp_nodes"], strict=True) if k == node]
            for d in order:
                if flags[(n, d)]:
                    continue
                if iou_plus_one(im["boxes"][j], im["det_boxes"][d]) > 0.5:
                    if any(grasp_ok(im["det_grasps"][d], g) for g in gts):
                        flags[(n, d)] = 1
                        break
    ranked = _pooled(images, cls)
    if not ranked:
        # Their fix (pytorch1.0, 498ee2e): cls_dets = np.zeros((0, 6)) when no image holds a
        # detection; the empty PR curve gives mrec [0, 1], mpre [0, 0], so AP 0. (That fixed
        # code gives 0 to a class without any ground truth too; such a class is NaN here, as in
        # voc_eval above, and the package leaves it out of the mean.)
        has_gt = any(c == cls for im in images for c in im["classes"])
        return 0.0 if has_gt else math.nan
    if gt_count == 0:
        return math.nan
    tp = np.array([flags[(n, d)] for _, n, d in ranked], float)
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    return voc_ap(ctp / gt_count, ctp / (ctp + cfp), False)


def relation_counts(im, threshold=0.5):
    """(tp, fp, n_gt) of one image."""
    n = len(im["classes"])
    gt = np.full((n, n), NONE)
    for o1 in range(n):
        for o2 in range(n):
            if o1 == o2:
                continue
            if im["nodes"][o2] in im["children"][o1]:
                gt[o1, o2] = PARENT
            elif im["nodes"][o2] in im["fathers"][o1]:
                gt[o1, o2] = CHILD
    kept = [d for d in range(len(im["det_scores"])) if im["det_scores"][d] > threshold]
    kept.sort(key=lambda d: (im["det_classes"][d], -im["det_scores"][d]))  # emission order
    ngt = n * (n - 1) // 2
    if len(kept) < 2:
        return 0, 0, ngt
    match = {}
    for d in kept:
        ovs = np.array([iou_plus_one(im["det_boxes"][d], im["boxes"][j])
                        if im["classes"][j] == im["det_classes"][d] else 0.0 for j in range(n)])
        for j in np.argsort(ovs)[::-1]:
            if ovs[j] > 0.5 and j not in match.values():
                match[d] = j
                break
            if ovs[j] < 0.5:
                break
    tp = fp = 0
    for a in range(len(kept)):
        for b in range(a + 1, len(kept)):
            d1, d2 = kept[a], kept[b]
            if d1 in match and d2 in match and im["det_rel"][d1][d2] == gt[match[d1], match[d2]]:
                tp += 1
            else:
                fp += 1
    return tp, fp, ngt


def evaluate(images, num_classes, threshold=0.5):
    """Per-class APs (fractions, NaN where theirs is NaN) and the relationship sums."""
    per_class = {c: (*voc_eval(images, c), ap_with_grasp(images, c))
                 for c in range(1, num_classes)}
    counts = [relation_counts(im, threshold) for im in images]
    tp, fp, ngt = (sum(c[k] for c in counts) for k in range(3))
    acc = sum(c[1] == 0 and c[0] == c[2] for c in counts)
    return {"per_class": per_class, "rel": (tp, fp, ngt), "accurate": acc,
            "per_image": counts}
