"""Depth image geometry: intrinsics, back-projection, the grasp point and surface normals.

Frames and conventions:

* image: pixel ``(u, v)`` = (x right, y down); the pixel in row ``r``, column ``c`` has its centre
  at ``(u, v) = (c, r)`` (0-based, the OpenCV convention, matching the box/grasp coordinates).
* depth image: (H, W) float, the camera-frame **z** of each pixel's surface point (not the ray
  length), in the camera frame's units (e.g. metres). Zero, negative and non-finite (NaN, inf)
  values are *missing*.
* camera frame: pinhole, origin at the optical centre, x right, y down, z forward (into the scene):
  ``X = (u - cx) z / fx``, ``Y = (v - cy) z / fy``, ``Z = z``.
* normals: unit vectors, oriented **toward the camera** (``n . P < 0`` for the surface point P).

NumPy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels: focal lengths ``fx, fy`` and principal point ``cx, cy``."""

    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_matrix(cls, k) -> CameraIntrinsics:
        """From a 3x3 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        k = np.asarray(k, dtype=np.float64)
        return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def valid_depth(depth) -> np.ndarray:
    """Bool mask of usable depth values: finite and > 0."""
    d = np.asarray(depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > 0)


def backproject(u, v, z, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Pixels ``(u, v)`` with depth ``z`` (broadcastable arrays) -> camera-frame points (..., 3)."""
    u, v, z = (np.asarray(a, dtype=np.float64) for a in (u, v, z))
    k = intrinsics
    return np.stack(np.broadcast_arrays((u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z), axis=-1)


def project(points, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Camera-frame points (..., 3) -> pixels (..., 2) ``(u, v)``."""
    p = np.asarray(points, dtype=np.float64)
    k = intrinsics
    return np.stack([k.fx * p[..., 0] / p[..., 2] + k.cx, k.fy * p[..., 1] / p[..., 2] + k.cy],
                    axis=-1)


def depth_to_points(depth, intrinsics: CameraIntrinsics, row0: int = 0,
                    col0: int = 0) -> np.ndarray:
    """A depth image (or a crop starting at ``(row0, col0)``) -> (H, W, 3) camera-frame points,
    NaN where the depth is missing."""
    d = np.asarray(depth, dtype=np.float64)
    h, w = d.shape
    z = np.where(valid_depth(d), d, np.nan)
    rows, cols = np.mgrid[row0:row0 + h, col0:col0 + w]
    return backproject(cols, rows, z, intrinsics)


def rect_mask(grasp, shape) -> np.ndarray:
    """(H, W) bool: pixels whose centre lies inside the grasp rectangle (boundary included).

    grasp: ``(cx, cy, w, h, theta_deg)`` (:mod:`mtgrasp_jax.geometry.grasps`); shape: (H, W).
    """
    gx, gy, gw, gh, th = (float(x) for x in np.asarray(grasp, dtype=np.float64)[:5])
    t = np.radians(th)
    ux, uy = np.cos(t), np.sin(t)
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    dx, dy = cols - gx, rows - gy
    eps = 1e-9
    along_w = dx * ux + dy * uy          # along the opening direction u
    along_h = -dx * uy + dy * ux         # along the jaw direction v = (-sin, cos)
    return (np.abs(along_w) <= 0.5 * gw + eps) & (np.abs(along_h) <= 0.5 * gh + eps)


class GraspPoint(NamedTuple):
    """The grasp point in the image: pixel ``(u, v)``, its depth, and whether it is a fallback."""

    u: float
    v: float
    depth: float
    fallback: bool


def grasp_point(depth, grasp, tolerance: float = 0.0, on_missing: str = "raise") -> GraspPoint:
    """The point inside the grasp rectangle closest to the camera (minimum valid depth).

    Among the pixels whose centre lies in the rectangle and whose depth is valid, those within
    ``tolerance`` of the minimum depth compete, and the one nearest the rectangle centre wins
    (exact ties: first in row-major order); with ``tolerance=0`` it is the minimum-depth pixel.

    Args:
      depth: (H, W) depth image (module docstring: zeros/NaN missing).
      grasp: ``(cx, cy, w, h, theta_deg)`` in the depth image's pixels.
      tolerance: depth band above the minimum treated as equal (same units as ``depth``).
      on_missing: what to do when no pixel in the rectangle has a valid depth: ``"raise"``
        (ValueError), or ``"nearest"``: use the valid pixel nearest the rectangle centre anywhere
        in the image (``fallback=True`` in the result).
    Returns: :class:`GraspPoint`.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    g = np.asarray(grasp, dtype=np.float64)
    ok = valid_depth(d)
    inside = rect_mask(g, d.shape) & ok
    rows, cols = np.nonzero(inside)
    fallback = False
    if rows.size == 0:
        if on_missing == "raise":
            raise ValueError(
                f"no valid depth inside the grasp rectangle {np.round(g, 2).tolist()} "
                "(all pixels zero/NaN or outside the image); pass on_missing='nearest' to fall "
                "back to the valid pixel nearest its centre")
        if on_missing != "nearest":
            raise ValueError(f"on_missing must be 'raise' or 'nearest', got {on_missing!r}")
        rows, cols = np.nonzero(ok)
        if rows.size == 0:
            raise ValueError("the depth image has no valid pixel")
        fallback = True
        cand = np.ones(rows.size, dtype=bool)
    else:
        z = d[rows, cols]
        cand = z <= z.min() + tolerance
    dist2 = (cols - g[0]) ** 2 + (rows - g[1]) ** 2
    dist2 = np.where(cand, dist2, np.inf)
    k = int(np.argmin(dist2))
    return GraspPoint(float(cols[k]), float(rows[k]), float(d[rows[k], cols[k]]), fallback)


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, v / n, np.nan)


def surface_normals(depth, intrinsics: CameraIntrinsics, max_depth_jump: float | None = None,
                    row0: int = 0, col0: int = 0) -> np.ndarray:
    """Per-pixel unit surface normals (H, W, 3) in the camera frame, oriented toward the camera.

    Each pixel's point P is back-projected, as are its 4-neighbours R (right), D (down), L (left),
    U (up). The four triangles ``(R-P) x (D-P)``, ``(D-P) x (L-P)``, ``(L-P) x (U-P)``,
    ``(U-P) x (R-P)`` (all of the same orientation) give unit normals; a triangle is skipped when
    one of its points has missing depth or, with ``max_depth_jump``, when a neighbour's depth
    differs from P's by more than that (a depth edge). The pixel's normal is the normalised mean
    of its usable triangles, flipped to point toward the camera; NaN where none is usable.

    ``row0, col0``: the position of ``depth`` in the full image when it is a crop (for the
    back-projection).
    """
    d = np.asarray(depth, dtype=np.float64)
    pts = depth_to_points(d, intrinsics, row0, col0)
    pad = np.pad(pts, ((1, 1), (1, 1), (0, 0)), constant_values=np.nan)
    p = pad[1:-1, 1:-1]
    nb = {"R": pad[1:-1, 2:], "D": pad[2:, 1:-1], "L": pad[1:-1, :-2], "U": pad[:-2, 1:-1]}
    total = np.zeros_like(p)
    count = np.zeros(p.shape[:2])
    for a, b in (("R", "D"), ("D", "L"), ("L", "U"), ("U", "R")):
        n = _unit(np.cross(nb[a] - p, nb[b] - p))
        ok = np.all(np.isfinite(n), axis=-1)
        if max_depth_jump is not None:
            with np.errstate(invalid="ignore"):
                ok &= (np.abs(nb[a][..., 2] - p[..., 2]) <= max_depth_jump)
                ok &= (np.abs(nb[b][..., 2] - p[..., 2]) <= max_depth_jump)
        # orient toward the camera: the camera is at the origin, so n . P < 0
        sign = np.where(np.sum(np.where(ok[..., None], n, 0.0) * np.nan_to_num(p), -1) > 0,
                        -1.0, 1.0)
        total += np.where(ok[..., None], n * sign[..., None], 0.0)
        count += ok
    mean = np.where(count[..., None] > 0, total / np.maximum(count, 1)[..., None], np.nan)
    return _unit(mean)


def mean_normal(depth, intrinsics: CameraIntrinsics, u: float, v: float, radius: int = 5,
                max_depth_jump: float | None = None) -> np.ndarray:
    """The mean surface normal around pixel ``(u, v)``: (3,) unit, camera frame, toward the camera.

    Averages the per-pixel normals of :func:`surface_normals` over the square window of pixels
    within ``radius`` (Chebyshev distance, so (2 radius + 1)^2 pixels, clipped to the image) of
    the pixel containing ``(u, v)``, skipping pixels without a normal, then renormalises.
    Raises ValueError when no pixel of the window has a normal.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    h, w = d.shape
    r, c = int(round(float(v))), int(round(float(u)))
    if not (0 <= r < h and 0 <= c < w):
        raise ValueError(f"pixel ({u}, {v}) is outside the {w}x{h} depth image")
    radius = int(radius)
    if radius < 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    # crop with a one-pixel margin so the window's border pixels see their neighbours
    r0, r1 = max(r - radius - 1, 0), min(r + radius + 2, h)
    c0, c1 = max(c - radius - 1, 0), min(c + radius + 2, w)
    normals = surface_normals(d[r0:r1, c0:c1], intrinsics, max_depth_jump, r0, c0)
    win = normals[max(r - radius, 0) - r0:min(r + radius + 1, h) - r0,
                  max(c - radius, 0) - c0:min(c + radius + 1, w) - c0].reshape(-1, 3)
    win = win[np.all(np.isfinite(win), axis=-1)]
    if win.shape[0] == 0:
        raise ValueError(f"no surface normal available within radius {radius} of ({u}, {v}) "
                         "(missing depth there)")
    m = win.mean(axis=0)
    norm = np.linalg.norm(m)
    if norm < 1e-12:
        raise ValueError(f"surface normals around ({u}, {v}) cancel out")
    return m / norm
