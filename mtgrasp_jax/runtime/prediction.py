"""One image's network outputs as NumPy arrays in original pixels (NumPy only, no JAX).

Shared by the in-process ``inference.Predictor`` and the exported model's loader
(``runtime/exported.py``): ``unpad`` turns the padded, fixed-size outputs of ``predict`` (canvas
pixels) into a :class:`Prediction`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mtgrasp_jax.labels import NONE, NUM_RELATIONS


@dataclasses.dataclass(frozen=True)
class Prediction:
    """One image's detections (sorted by score), in original image pixels.

    boxes (N, 4) x1y1x2y2; classes (N,) int; scores (N,); grasps (N, T, 5) each detection's
    top-T candidates by score; grasp_scores (N, T); relation_probs (N, N, 3): the combined
    probabilities (PARENT, CHILD, NONE) of the pair (i, j); pairs outside the relation slots or
    below the relation score threshold are certain NONE; relation_valid (N, N) marks the pairs
    the network scored.
    """

    boxes: np.ndarray
    classes: np.ndarray
    scores: np.ndarray
    grasps: np.ndarray
    grasp_scores: np.ndarray
    relation_probs: np.ndarray
    relation_valid: np.ndarray

    def relation_matrix(self) -> np.ndarray:
        """(N, N) int relation ids: argmax of the combined probabilities on scored pairs."""
        rel = np.argmax(self.relation_probs, axis=-1).astype(np.int32)
        return np.where(self.relation_valid, rel, NONE).astype(np.int32)


def unpad(out: dict, index: int, scale: float) -> Prediction:
    """The ``index``-th image of a padded ``predict`` output, back in original pixels."""
    valid = np.asarray(out["valid"][index], bool)
    keep = np.flatnonzero(valid)
    n = len(keep)
    grasps = np.asarray(out["grasps"][index], np.float64)[keep].copy()
    grasps[..., :4] /= scale
    d = out["relations"].shape[1]
    probs = np.zeros((n, n, NUM_RELATIONS))
    probs[..., NONE] = 1.0
    rvalid = np.zeros((n, n), bool)
    slots = keep[keep < d]
    m = len(slots)  # the valid detections are the first ones (sorted by score)
    probs[:m, :m] = np.asarray(out["relations"][index], np.float64)[np.ix_(slots, slots)]
    rvalid[:m, :m] = np.asarray(out["relation_valid"][index], bool)[np.ix_(slots, slots)]
    probs[~rvalid] = np.eye(NUM_RELATIONS)[NONE]
    return Prediction(
        boxes=np.asarray(out["boxes"][index], np.float64)[keep] / scale,
        classes=np.asarray(out["classes"][index])[keep].astype(np.int32),
        scores=np.asarray(out["scores"][index], np.float64)[keep],
        grasps=grasps, grasp_scores=np.asarray(out["grasp_scores"][index], np.float64)[keep],
        relation_probs=probs, relation_valid=rvalid)


def to_detections(pred: Prediction, class_names, score_threshold: float = 0.0):
    """A :class:`Prediction` -> ``runtime.detections.Detections`` (the planner's input), keeping
    detections with score > ``score_threshold``."""
    from mtgrasp_jax.runtime.detections import Detections

    keep = np.flatnonzero(pred.scores > score_threshold)
    return Detections(boxes=pred.boxes[keep], classes=pred.classes[keep],
                      scores=pred.scores[keep], grasps=pred.grasps[keep],
                      grasp_scores=pred.grasp_scores[keep],
                      relation_probs=pred.relation_probs[np.ix_(keep, keep)],
                      class_names=tuple(class_names))
