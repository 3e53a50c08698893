"""Rotated Jaccard against shapely's exact polygon clipping, and the correctness test."""

import numpy as np
import pytest
from shapely.geometry import Polygon

from mtgrasp_jax.geometry import grasps, jaccard


def _shapely_jaccard(a, b):
    pa = Polygon(grasps.rect_to_corners(np.asarray(a, float)))
    pb = Polygon(grasps.rect_to_corners(np.asarray(b, float)))
    return pa.intersection(pb).area / pa.union(pb).area


def test_random_pairs_match_shapely():
    rng = np.random.default_rng(0)
    for _ in range(400):
        a = [rng.uniform(0, 40), rng.uniform(0, 40), rng.uniform(1, 40), rng.uniform(1, 20),
             rng.uniform(-90, 90)]
        b = [a[0] + rng.normal(0, 8), a[1] + rng.normal(0, 8), rng.uniform(1, 40),
             rng.uniform(1, 20), rng.uniform(-90, 90)]
        assert jaccard.rotated_jaccard(a, b) == pytest.approx(_shapely_jaccard(a, b), abs=1e-9)


@pytest.mark.parametrize("b, want", [
    ([10, 10, 20, 6, 30], 1.0),                   # identical
    ([200, 10, 20, 6, 30], 0.0),                  # disjoint
    ([10, 10, 10, 3, 30], 30.0 / 120.0),          # nested, same centre and angle
    ([10, 10, 20, 6, 210], 1.0),                  # same rectangle, angle + 180
    ([10, 10, 6, 20, -60], 1.0),                  # same rectangle with w/h swapped, +90 deg
])
def test_designed_cases(b, want):
    a = [10, 10, 20, 6, 30]
    assert jaccard.rotated_jaccard(a, b) == pytest.approx(want, abs=1e-9)
    assert jaccard.rotated_jaccard(a, b) == pytest.approx(_shapely_jaccard(a, b), abs=1e-9)


def test_ninety_degree_rotated_square_cross():
    a = [0, 0, 20, 4, 0]
    b = [0, 0, 20, 4, 90]
    # A cross: intersection 4x4 = 16, union 80 + 80 - 16.
    assert jaccard.rotated_jaccard(a, b) == pytest.approx(16 / 144)


def test_grasp_is_correct_thresholds():
    gt = np.array([[50, 50, 40, 10, 10.0]])
    assert jaccard.grasp_is_correct([50, 50, 40, 10, 10.0], gt)
    assert jaccard.grasp_is_correct([50, 50, 40, 10, 39.0], gt)      # 29 deg
    assert not jaccard.grasp_is_correct([50, 50, 40, 10, 40.5], gt)  # 30.5 deg
    assert jaccard.grasp_is_correct([50, 50, 40, 10, -80.0], np.array([[50, 50, 40, 10, 89.0]]))
    assert not jaccard.grasp_is_correct([90, 50, 40, 10, 10.0], gt)  # Jaccard 0
    # Jaccard just around 0.25: a shifted copy along w; overlap (40-s)/(40+s) with s shift.
    s_ok, s_bad = 23.0, 25.0  # (17/63 = 0.27 ok), (15/65 = 0.23 not)
    assert jaccard.grasp_is_correct([50 + s_ok * np.cos(np.radians(10)),
                                     50 + s_ok * np.sin(np.radians(10)), 40, 10, 10.0], gt)
    assert not jaccard.grasp_is_correct([50 + s_bad * np.cos(np.radians(10)),
                                         50 + s_bad * np.sin(np.radians(10)), 40, 10, 10.0], gt)
    assert not jaccard.grasp_is_correct([50, 50, 40, 10, 10.0], np.zeros((0, 5)))
