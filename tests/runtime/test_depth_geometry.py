"""Synthetic depth images: a tilted plane (normals) and a box on a table (grasp point)."""

import cv2
import numpy as np
import pytest

from mtgrasp_jax.geometry.grasps import rect_to_corners
from mtgrasp_jax.runtime.depth import (
    CameraIntrinsics,
    grasp_point,
    mean_normal,
    rect_mask,
    surface_normals,
)

K = CameraIntrinsics(fx=300.0, fy=300.0, cx=79.5, cy=59.5)
H, W = 120, 160


def plane_depth(normal, point, h=H, w=W, k=K):
    """Depth (camera z) of the plane n . X = n . point seen through each pixel."""
    rows, cols = np.mgrid[0:h, 0:w]
    rays = np.stack([(cols - k.cx) / k.fx, (rows - k.cy) / k.fy, np.ones((h, w))], axis=-1)
    return float(np.dot(normal, point)) / (rays @ normal)


def sprinkle(depth, rng, frac=0.05):
    d = depth.copy()
    m = rng.uniform(size=d.shape)
    d[m < frac / 2] = 0.0
    d[(m >= frac / 2) & (m < frac)] = np.nan
    return d


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b),
                                        -1, 1)))


@pytest.mark.parametrize("tilt,axis", [(0.0, 0), (25.0, 0), (40.0, 1), (-30.0, 1)])
def test_tilted_plane_normal(tilt, axis):
    rng = np.random.default_rng(int(tilt) + 100 * axis)
    a = np.radians(tilt)
    # the plane's normal toward the camera: -z turned by `tilt` about the x (axis 0) or y axis
    n = np.array([0.0, np.sin(a), -np.cos(a)]) if axis == 0 else \
        np.array([np.sin(a), 0.0, -np.cos(a)])
    depth = plane_depth(n, np.array([0.0, 0.0, 1.0]))
    depth = depth + rng.normal(scale=2e-4, size=depth.shape)  # 0.2 mm noise at 1 m
    depth = sprinkle(depth, rng)
    for u, v in [(80, 60), (30, 20), (150, 110)]:
        got = mean_normal(depth, K, u, v, radius=6)
        assert abs(np.linalg.norm(got) - 1) < 1e-9
        assert angle_deg(got, n) < 1.0, (u, v, got, n)
    per_pixel = surface_normals(depth, K)
    ok = np.all(np.isfinite(per_pixel), axis=-1)
    assert ok.mean() > 0.9
    # every normal points toward the camera: n . P < 0 (P ~ the ray direction)
    assert np.all(per_pixel[ok][:, 2] < 0)


def box_scene(rng):
    depth = np.full((H, W), 1.0)                 # table, fronto-parallel, 1 m away
    top = (slice(40, 70), slice(60, 100))        # box top: rows 40..69, cols 60..99
    depth[top] = 0.8
    depth[50:55, 70:75] = 0.79                   # a small bump: the unique minimum
    depth = sprinkle(depth, rng, frac=0.1)
    depth[52, 72] = 0.0                          # missing pixels are never the minimum
    depth[51, 71] = np.nan
    return depth


def test_box_on_table_grasp_point():
    rng = np.random.default_rng(0)
    depth = box_scene(rng)
    # a rectangle across the box, wider than it (its ends are on the table), tilted 20 degrees
    g = np.array([80.0, 55.0, 70.0, 14.0, 20.0])
    gp = grasp_point(depth, g)
    assert not gp.fallback
    assert gp.depth == pytest.approx(0.79)
    assert 50 <= gp.v < 55 and 70 <= gp.u < 75
    # independent check: brute force over the pixels inside the OpenCV polygon of the corners
    poly = rect_to_corners(g).astype(np.float32)
    best = None
    for r in range(H):
        for c in range(W):
            z = depth[r, c]
            if np.isfinite(z) and z > 0 and cv2.pointPolygonTest(poly, (c, r), False) >= 0:
                best = z if best is None else min(best, z)
    assert gp.depth == best
    # without the bump, the whole flat top ties; tolerance picks the pixel nearest the centre
    depth2 = depth.copy()
    depth2[50:55, 70:75] = 0.8
    gp2 = grasp_point(depth2, g, tolerance=1e-6)
    assert gp2.depth == pytest.approx(0.8)
    assert np.hypot(gp2.u - 80, gp2.v - 55) <= 1.0


def test_rect_mask_matches_opencv_polygon():
    g = np.array([70.3, 50.8, 40.0, 16.0, -35.0])
    mask = rect_mask(g, (H, W))
    poly = rect_to_corners(g).astype(np.float64)
    dist = np.array([[cv2.pointPolygonTest(poly.astype(np.float32), (c, r), True)
                      for c in range(W)] for r in range(H)])
    clear = np.abs(dist) > 1e-3                 # ignore pixels on the boundary itself
    np.testing.assert_array_equal(mask[clear], (dist >= 0)[clear])
    assert mask.sum() == pytest.approx(40 * 16, rel=0.1)


def test_missing_depth_inside_rectangle():
    depth = np.full((H, W), 1.0)
    depth[40:60, 60:100] = 0.0
    g = np.array([80.0, 50.0, 10.0, 6.0, 0.0])
    with pytest.raises(ValueError, match="no valid depth"):
        grasp_point(depth, g)
    gp = grasp_point(depth, g, on_missing="nearest")
    assert gp.fallback and gp.depth == 1.0 and gp.v == 60.0 and gp.u == 80.0  # nearest valid row
    with pytest.raises(ValueError, match="no surface normal"):
        mean_normal(depth, K, 80, 50, radius=3)


def test_depth_jump_rejection_at_box_edge():
    depth = np.full((H, W), 1.0)
    depth[40:70, 60:100] = 0.8                  # box top, sharp edge at column 60
    n_mixed = mean_normal(depth, K, 61, 55, radius=4)
    n_clean = mean_normal(depth, K, 61, 55, radius=4, max_depth_jump=0.01)
    assert angle_deg(n_clean, [0, 0, -1]) < 1.0  # the flat box top
    assert angle_deg(n_mixed, [0, 0, -1]) > angle_deg(n_clean, [0, 0, -1])
