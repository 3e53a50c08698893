"""The two evaluation protocols, and the two primitives in which they differ.

``evaluate.py --protocol`` picks one (docs/metrics.md#protocols has the rules side by side):

* ``"ours"`` (the default): the metrics as docs/metrics.md defines them;
* ``"authors"``: the authors' VMRD evaluation at their commit a2f7b43
  (``datasets/vmrd.py``: ``evaluate_relationships``, ``do_rel_single_image_eval``,
  ``evaluate_multigrasp_MRFPPI``; ``datasets/voc_eval.py``), reproduced rule by rule, for
  figures comparable with the paper's Tables I and II.

They differ in five rules. Two are primitives defined here:

* **box IoU** (:func:`box_iou`): ours uses continuous boxes (width ``x2 - x1``,
  ``geometry/boxes.pairwise_iou``); theirs adds 1 to every width and height ("+1" pixel boxes),
  in the detection IoU of both mAPs and of the relationship matching;
* **VOC07 11-point thresholds** (:func:`voc07_thresholds`): ours are k / 10 less 1e-12, so a
  recall of exactly 0.3 counts for the point 0.3; theirs are ``np.arange(0, 1.1, 0.1)``
  compared with ``recall >= t``, whose 0.3, 0.6 and 0.7 lie a rounding step above those
  values.

The other three live where they act: the mAP-with-grasp matching order and its ground-truth
counting (``metrics.py``), and the relation ground truth read from one side of the annotation
in the detection order of their network (``relations.py``, ``annotated_relations.py``).
"""

from __future__ import annotations

import numpy as np

from mtgrasp_jax.geometry.boxes import CONTINUOUS, PY_FASTER_RCNN

OURS = "ours"
AUTHORS = "authors"
PROTOCOLS = (OURS, AUTHORS)


def check_protocol(protocol: str) -> str:
    """``protocol`` itself; ``ValueError`` unless it is one of ``PROTOCOLS``."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: expected one of {PROTOCOLS}, got {protocol!r}")
    return protocol


def box_iou(boxes_a, boxes_b, protocol: str = OURS) -> np.ndarray:
    """(N, M) float64 IoU of x1y1x2y2 boxes under ``protocol`` (module docstring).

    ``"authors"``: intersection ``max(min(x2) - max(x1) + 1, 0) * max(min(y2) - max(y1) + 1,
    0)``, areas ``(x2 - x1 + 1) * (y2 - y1 + 1)``.
    """
    a = np.asarray(boxes_a, np.float64).reshape(-1, 4)
    b = np.asarray(boxes_b, np.float64).reshape(-1, 4)
    convention = CONTINUOUS if check_protocol(protocol) == OURS else PY_FASTER_RCNN
    return convention.pairwise_iou(a, b)


def voc07_thresholds(protocol: str = OURS) -> np.ndarray:
    """The 11 recall thresholds of the VOC07 AP: a point counts where ``recall >= t``."""
    if check_protocol(protocol) == OURS:
        return np.arange(11) / 10.0 - 1e-12
    return np.arange(0.0, 1.1, 0.1)
