"""Rotated Jaccard index of grasp rectangles and the "grasp is correct" test (NumPy, evaluation).

The intersection of two convex quadrilaterals is computed exactly by Sutherland-Hodgman
clipping; areas by the shoelace formula. Rectangles are given as 5-tuples (see
``geometry/grasps.py``) or as corners (4, 2); nothing depends on the angle convention beyond
``rect_to_corners``.
"""

from __future__ import annotations

import numpy as np

from mtgrasp_jax.geometry.grasps import angle_difference, rect_to_corners

JACCARD_THRESHOLD = 0.25
ANGLE_THRESHOLD_DEG = 30.0


def polygon_area(poly: np.ndarray) -> float:
    """Unsigned shoelace area of a simple polygon (n, 2)."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _ccw(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    signed = np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))
    return poly if signed >= 0 else poly[::-1]


def convex_intersection(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Intersection polygon of two convex polygons (n, 2), (m, 2) -> (k, 2) (k may be 0)."""
    out = _ccw(np.asarray(subject, dtype=np.float64))
    clip = _ccw(np.asarray(clip, dtype=np.float64))
    for i in range(len(clip)):
        if len(out) == 0:
            break
        a, b = clip[i], clip[(i + 1) % len(clip)]
        edge = b - a
        # side > 0: inside (left of the ccw edge)
        side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])
        new = []
        n = len(out)
        for j in range(n):
            p, q = out[j], out[(j + 1) % n]
            sp, sq = side[j], side[(j + 1) % n]
            if sp >= 0:
                new.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                new.append(p + t * (q - p))
        out = np.array(new) if new else np.zeros((0, 2))
    return out


def jaccard_corners(corners_a: np.ndarray, corners_b: np.ndarray) -> float:
    """Jaccard index (intersection / union area) of two quadrilaterals given as (4, 2) corners."""
    inter = polygon_area(convex_intersection(corners_a, corners_b))
    union = polygon_area(np.asarray(corners_a, float)) + polygon_area(
        np.asarray(corners_b, float)) - inter
    return inter / union if union > 0 else 0.0


def rotated_jaccard(rect_a, rect_b) -> float:
    """Jaccard index of two grasp 5-tuples ``(cx, cy, w, h, theta)``."""
    return jaccard_corners(rect_to_corners(np.asarray(rect_a, np.float64)),
                           rect_to_corners(np.asarray(rect_b, np.float64)))


def grasp_is_correct(pred, gts, jaccard_threshold=JACCARD_THRESHOLD,
                     angle_threshold=ANGLE_THRESHOLD_DEG) -> bool:
    """True when ``pred`` (5,) matches at least one of ``gts`` (G, 5).

    A match: angle difference (mod 180) < ``angle_threshold`` degrees AND rotated Jaccard >
    ``jaccard_threshold`` (the grasp rule of docs/metrics.md).
    """
    pred = np.asarray(pred, np.float64)
    gts = np.asarray(gts, np.float64).reshape(-1, 5)
    if len(gts) == 0:
        return False
    dangle = np.abs(angle_difference(gts[:, 4], pred[4]))
    pc = rect_to_corners(pred)
    for g in np.nonzero(dangle < angle_threshold)[0]:
        if jaccard_corners(pc, rect_to_corners(gts[g])) > jaccard_threshold:
            return True
    return False
