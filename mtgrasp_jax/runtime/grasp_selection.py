"""Grasp selection (paper section "Grasping"): among an object's top-N candidates by score, the one
whose centre is closest to the object's box centre.

Pixels of the original image, x right, y down; grasps ``(cx, cy, w, h, theta_deg)``
(:mod:`mtgrasp_jax.geometry.grasps`), boxes x1y1x2y2 (:mod:`mtgrasp_jax.geometry.boxes`).
NumPy only.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


def usable_candidates(grasps, grasp_scores, valid=None) -> np.ndarray:
    """(N, K) bool: the candidates :func:`select_grasps` may choose: a finite score, five finite
    numbers, and ``valid`` (when given) true.

    Args:
      grasps: (N, K, 5) ``(cx, cy, w, h, theta_deg)``. grasp_scores: (N, K).
      valid: optional (N, K) bool mask of real (non-padding) candidates.
    """
    grasps = np.asarray(grasps, dtype=np.float64)
    scores = np.asarray(grasp_scores, dtype=np.float64)
    if scores.ndim != 2 or grasps.shape != scores.shape + (5,):
        raise ValueError(f"shapes: grasps {grasps.shape}, scores {scores.shape}; expected "
                         "(N, K, 5), (N, K)")
    ok = np.isfinite(scores) & np.all(np.isfinite(grasps), axis=-1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    return ok


def select_grasps(grasps, grasp_scores, boxes, top_n: int = 3, valid=None):
    """Pick one grasp per object, vectorised over objects.

    For each object: rank its valid candidates by score (highest first; ties keep the candidate
    order), keep the first ``top_n``, and take the one whose centre ``(cx, cy)`` is closest
    (Euclidean, pixels) to the box centre ``((x1 + x2) / 2, (y1 + y2) / 2)``; a distance tie goes
    to the higher-scoring candidate.

    Args:
      grasps: (N, K, 5) candidates ``(cx, cy, w, h, theta_deg)``.
      grasp_scores: (N, K) their scores. NaN scores count as invalid.
      boxes: (N, 4) x1y1x2y2 object boxes.
      top_n: how many top-scoring candidates compete on distance (>= 1; the paper uses 3).
      valid: optional (N, K) bool mask of real (non-padding) candidates.
    Returns:
      ``(index, grasp)``: index (N,) int, the chosen candidate's position in axis K, or -1 for an
      object with no valid candidate (the flag: test ``index >= 0``); grasp (N, 5) the chosen
      candidates, whose rows where ``index`` is -1 are NaN (no grasp: never draw or execute
      them). :func:`select_detection_grasps` returns only the objects that have a grasp.
    """
    if top_n < 1:
        raise ValueError(f"top_n must be >= 1, got {top_n}")
    grasps = np.asarray(grasps, dtype=np.float64)
    scores = np.asarray(grasp_scores, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64)
    n, k = scores.shape
    if grasps.shape != (n, k, 5) or boxes.shape != (n, 4):
        raise ValueError(f"shapes: grasps {grasps.shape}, scores {scores.shape}, boxes "
                         f"{boxes.shape}; expected (N, K, 5), (N, K), (N, 4)")
    ok = usable_candidates(grasps, scores, valid)
    if k == 0:
        return np.full(n, -1, dtype=np.int64), np.full((n, 5), np.nan)

    # Rank by score among valid candidates; a stable sort keeps the candidate order on ties.
    key = np.where(ok, -scores, np.inf)
    order = np.argsort(key, axis=1, kind="stable")             # (N, K)
    m = min(top_n, k)
    top = order[:, :m]                                         # (N, m)
    top_ok = np.take_along_axis(ok, top, axis=1)               # (N, m)
    centres = np.take_along_axis(grasps[..., :2], top[..., None], axis=1)  # (N, m, 2)
    box_centre = 0.5 * (boxes[:, :2] + boxes[:, 2:])           # (N, 2)
    dist = np.linalg.norm(centres - box_centre[:, None, :], axis=-1)
    dist = np.where(top_ok, dist, np.inf)
    best = np.argmin(dist, axis=1)                             # first minimum = higher score
    index = np.take_along_axis(top, best[:, None], axis=1)[:, 0]
    has_any = top_ok.any(axis=1)
    index = np.where(has_any, index, -1).astype(np.int64)
    chosen = grasps[np.arange(n), np.maximum(index, 0)]
    chosen = np.where(has_any[:, None], chosen, np.nan)
    return index, chosen


class DetectionGrasps(NamedTuple):
    """The chosen grasp of each detection that has one (:func:`select_detection_grasps`).

    owner: (G,) int64, the detections (indices into the ``Detections``) that have a valid
      candidate, ascending; a detection without one has no row.
    index: (G,) int64, the chosen candidate's position in the detection's K candidates.
    grasps: (G, 5) float64, the chosen candidates ``(cx, cy, w, h, theta_deg)``, all finite.
    """

    owner: np.ndarray
    index: np.ndarray
    grasps: np.ndarray


def select_detection_grasps(detections, top_n: int = 3) -> DetectionGrasps:
    """:func:`select_grasps` on a :class:`~mtgrasp_jax.runtime.detections.Detections`, as
    :class:`DetectionGrasps`: one row per detection that has a valid candidate (finite,
    ``grasp_valid``), none for the others (``detections.has_grasp()`` is the same mask)."""
    index, chosen = select_grasps(detections.grasps, detections.grasp_scores, detections.boxes,
                                  top_n=top_n, valid=detections.grasp_valid)
    owner = np.flatnonzero(index >= 0).astype(np.int64)
    return DetectionGrasps(owner, index[owner], chosen[owner].reshape(-1, 5))
