"""The padded outputs of ``predict`` -> one image's ``Detections`` in original pixels (NumPy).

Shared by the in-process ``inference.Predictor`` and the exported model's loader
(``runtime/exported.py``). No JAX.
"""

from __future__ import annotations

import numpy as np

from mtgrasp_jax.labels import NONE, NUM_RELATIONS, mirror_relation
from mtgrasp_jax.runtime.detections import Detections, PaddedOutputs


def unpad(out: dict, index: int, scale: float, class_names, image_size=None) -> Detections:
    """The ``index``-th image of a padded ``predict`` output, back in original pixels.

    ``out``: the dict of ``MultiTaskNet.predict`` (canvas pixels; relations (B, D, D, 3) for the
    first D detection slots, ``relation_valid`` marking the pairs the network scored).
    Pairs that were not scored (beyond the D slots, below the relation score threshold) get
    certain NONE, so the returned ``relation_probs`` is (N, N, 3) over all detections.
    ``image_size``: the original image's ``(H, W)``, kept in the detections when given.
    """
    m = out["valid"].shape[1]
    d = out["relations"].shape[1]
    probs = np.zeros((m, m, NUM_RELATIONS))
    probs[..., NONE] = 1.0
    scored = np.zeros((m, m), bool)
    scored[:d, :d] = np.asarray(out["relation_valid"][index], bool)
    probs[:d, :d] = np.where(scored[:d, :d, None],
                             np.asarray(out["relations"][index], np.float64), probs[:d, :d])
    padded = PaddedOutputs(
        out["boxes"][index], out["classes"][index], out["scores"][index], out["valid"][index],
        out["grasps"][index], out["grasp_scores"][index], probs)
    return Detections.from_padded(padded, class_names=class_names, score_threshold=-np.inf,
                                  image_scale=scale, image_size=image_size)


def relation_labels(probs: np.ndarray) -> np.ndarray:
    """(N, N, 3) pair probabilities -> (N, N) relation ids: for each unordered pair the argmax
    of (i, j)'s probabilities, and its mirror at (j, i) (exactly mirrored even on ties);
    diagonal NONE."""
    n = probs.shape[0]
    rel = np.full((n, n), NONE, np.int32)
    i, j = np.triu_indices(n, 1)
    r = np.argmax(probs[i, j], axis=-1)
    rel[i, j] = r
    rel[j, i] = [mirror_relation(x) for x in r]
    return rel


def relation_matrix(det: Detections) -> np.ndarray:
    """(N, N) relation ids of the detections (``relation_labels`` of their probabilities)."""
    return relation_labels(det.relation_probs)
