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

What is refused (``ValueError``, so that a robot program never gets a grasp computed from input
the code cannot use correctly): intrinsics that are not four positive finite numbers; a depth
that is not a 2D float array (a bool mask, or integer values whose unit is unknown: convert
them to float in the camera frame's units first); a depth of another size than the image it
must be registered to (:func:`check_depth`).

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

    def __post_init__(self):
        # four positive finite numbers, else ValueError (zero or NaN focal lengths would only
        # show up later as a misleading "missing depth" or a grasp at NaN)
        for name in ("fx", "fy", "cx", "cy"):
            x = getattr(self, name)
            if isinstance(x, (bool, np.bool_, str, bytes)):
                raise ValueError(f"intrinsics {name} must be a number, got {x!r}")
            try:
                v = float(x)
            except (TypeError, ValueError):
                raise ValueError(f"intrinsics {name} must be a number, got {x!r}") from None
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"intrinsics {name} must be a positive finite number, got {x!r}")
            object.__setattr__(self, name, v)

    @classmethod
    def from_matrix(cls, k) -> CameraIntrinsics:
        """From a 3x3 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        try:
            k = np.asarray(k, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("the camera matrix must be a 3x3 array of numbers") from None
        if k.shape != (3, 3):
            raise ValueError(f"the camera matrix must be 3x3, got shape {k.shape}")
        return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def check_depth(depth, image_size=None, name: str = "depth") -> np.ndarray:
    """The depth image as (H, W) float64, after refusing what cannot be used correctly.

    Raises ValueError for: a bool array (a mask, not depth values); integer values (a raw
    sensor image: its unit is unknown here, e.g. millimetres; convert it to float in the camera
    frame's units, ``depth / 1000.0`` for metres); any other non-float dtype; a shape other than
    (H, W) or an empty image; and, with ``image_size = (H, W)``, a depth of another size than
    the image it must be registered to (a nearest-pixel read of another size would take the
    wrong pixels).
    """
    d = np.asarray(depth)
    kind = d.dtype.kind
    if kind == "b":
        raise ValueError(f"{name} is a bool array (a mask?), not depth values")
    if kind in "iu":
        raise ValueError(
            f"{name} has integer values ({d.dtype}) of unknown unit; convert it to float in the "
            "camera frame's units first (e.g. millimetres to metres: depth / 1000.0)")
    if kind != "f":
        raise ValueError(f"{name} must be a float array of depth values, got dtype {d.dtype}")
    if d.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) image, got shape {d.shape}")
    if d.size == 0:
        raise ValueError(f"{name} is empty (shape {d.shape})")
    if image_size is not None:
        h, w = (int(s) for s in image_size)
        if d.shape != (h, w):
            raise ValueError(
                f"{name} is {d.shape[1]}x{d.shape[0]} pixels (W x H) but the image it must be "
                f"registered to is {w}x{h}; give a depth image aligned pixel for pixel to it, "
                "or the depth image's own intrinsics to map between them")
    return d.astype(np.float64, copy=False)


def depth_pixels_in_image(shape, depth_intrinsics: CameraIntrinsics,
                          image_intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W, 2): where each depth pixel's centre ``(c, r)`` lies in the image's pixels.

    For a depth image seen from the image's own viewpoint (same optical centre and axes, e.g. a
    registered depth at another resolution) with its own intrinsics: the pixel's ray
    ``((c - cx_d) / fx_d, (r - cy_d) / fy_d, 1)`` meets the image at
    ``(fx (c - cx_d) / fx_d + cx, fy (r - cy_d) / fy_d + cy)``, whatever the depth.
    """
    kd, k = depth_intrinsics, image_intrinsics
    rows, cols = np.mgrid[0:int(shape[0]), 0:int(shape[1])]
    return np.stack([k.fx * (cols - kd.cx) / kd.fx + k.cx, k.fy * (rows - kd.cy) / kd.fy + k.cy],
                    axis=-1)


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
    d = check_depth(depth)
    h, w = d.shape
    z = np.where(valid_depth(d), d, np.nan)
    rows, cols = np.mgrid[row0:row0 + h, col0:col0 + w]
    return backproject(cols, rows, z, intrinsics)


def rect_mask(grasp, shape, coords=None) -> np.ndarray:
    """(H, W) bool: pixels whose centre lies inside the grasp rectangle (boundary included).

    grasp: ``(cx, cy, w, h, theta_deg)`` (:mod:`mtgrasp_jax.geometry.grasps`); shape: (H, W).
    coords: optional (H, W, 2) position ``(u, v)`` of each pixel's centre in the grasp's image
    (:func:`depth_pixels_in_image`); default: the pixel's own ``(c, r)``.
    """
    gx, gy, gw, gh, th = (float(x) for x in np.asarray(grasp, dtype=np.float64)[:5])
    t = np.radians(th)
    ux, uy = np.cos(t), np.sin(t)
    if coords is None:
        rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    else:
        cols, rows = coords[..., 0], coords[..., 1]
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


def grasp_point(depth, grasp, tolerance: float = 0.0, on_missing: str = "raise",
                image_coords=None) -> GraspPoint:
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
      image_coords: optional (H, W, 2) position of each depth pixel in the grasp's image, for a
        depth image that is not registered pixel for pixel to it (:func:`depth_pixels_in_image`);
        the rectangle and the distances to its centre are then taken in the image's pixels,
        and the result's ``(u, v)`` is still the depth pixel.
    Returns: :class:`GraspPoint`.
    Raises: ValueError for a depth :func:`check_depth` refuses, or no valid depth (above).
    """
    d = check_depth(depth)
    if on_missing not in ("raise", "nearest"):
        raise ValueError(f"on_missing must be 'raise' or 'nearest', got {on_missing!r}")
    if image_coords is not None:
        image_coords = np.asarray(image_coords, dtype=np.float64)
        if image_coords.shape != d.shape + (2,):
            raise ValueError(f"image_coords must be {d.shape + (2,)}, got {image_coords.shape}")
    g = np.asarray(grasp, dtype=np.float64)
    if g.shape[-1:] != (5,) or not np.all(np.isfinite(g)):
        raise ValueError(f"grasp must be five finite numbers (cx, cy, w, h, theta), got {g}")
    ok = valid_depth(d)
    inside = rect_mask(g, d.shape, image_coords) & ok
    rows, cols = np.nonzero(inside)
    fallback = False
    if rows.size == 0:
        if on_missing == "raise":
            raise ValueError(
                f"no valid depth inside the grasp rectangle {np.round(g, 2).tolist()} "
                "(all pixels zero/NaN or outside the image); pass on_missing='nearest' to fall "
                "back to the valid pixel nearest its centre")
        rows, cols = np.nonzero(ok)
        if rows.size == 0:
            raise ValueError("the depth image has no valid pixel")
        fallback = True
        cand = np.ones(rows.size, dtype=bool)
    else:
        z = d[rows, cols]
        cand = z <= z.min() + tolerance
    if image_coords is None:
        dist2 = (cols - g[0]) ** 2 + (rows - g[1]) ** 2
    else:
        dist2 = ((image_coords[rows, cols, 0] - g[0]) ** 2
                 + (image_coords[rows, cols, 1] - g[1]) ** 2)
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
    d = check_depth(depth)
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
    Raises ValueError when no pixel of the window has a normal, or for a depth
    :func:`check_depth` refuses.
    """
    d = check_depth(depth)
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
