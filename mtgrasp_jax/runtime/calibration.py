"""Coordinate transformation: a least-squares affine map fitted from reference point pairs.

Model: ``dst = A @ src + b`` with ``A`` (d_out, d_in) and ``b`` (d_out,), d_in, d_out in {2, 3},
fitted by linear least squares from ``n >= 4`` pairs (the paper uses four reference points).

Which source frame the robot pipeline uses, and why
---------------------------------------------------
:func:`~mtgrasp_jax.runtime.robot_grasp.plan_robot_grasp` uses a **3D -> 3D** map from the
*camera frame* (metric points back-projected from pixels and depth with the intrinsics,
:mod:`mtgrasp_jax.runtime.depth`) to the robot frame; fit it with :func:`fit_camera_to_robot`
from >= 4 non-coplanar reference points given by pixel + depth and robot coordinates.

* It is exact for a pinhole camera: camera -> robot is a rigid motion, which is affine, while a
  direct affine map from ``(u, v, depth)`` to the robot is not (``x = (u - cx) depth / fx`` is
  bilinear), and a 2D ``(u, v) -> (x, y)`` map is only right on one table plane.
* The same linear part maps *directions* (approach vector, closing direction) consistently.
* The extra freedom of an affine (vs rigid) fit absorbs a small scale error of the intrinsics.

The paper's 2D plane map ``(u, v) -> (x, y)`` (or ``-> (x, y, z)`` on the table plane) is
available from :func:`fit_affine` directly, for users who want it.

NumPy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_POINTS = 4


@dataclass(frozen=True)
class AffineTransform:
    """``dst = matrix @ src + offset``.

    Attributes:
      matrix: (d_out, d_in) linear part.
      offset: (d_out,) translation.
      rms_residual: sqrt(mean_i ||fit(src_i) - dst_i||^2) over the fitting points, in dst units
        (0 when the transform was not fitted).
      max_residual: max_i ||fit(src_i) - dst_i||.
      num_points: how many pairs it was fitted from.
    """

    matrix: np.ndarray
    offset: np.ndarray
    rms_residual: float = 0.0
    max_residual: float = 0.0
    num_points: int = 0

    @property
    def in_dim(self) -> int:
        return int(self.matrix.shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.matrix.shape[0])

    def apply(self, points) -> np.ndarray:
        """Map points (..., d_in) -> (..., d_out)."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape[-1] != self.in_dim:
            raise ValueError(f"points must be (..., {self.in_dim}), got {pts.shape}")
        return pts @ self.matrix.T + self.offset

    __call__ = apply

    def apply_vector(self, vectors) -> np.ndarray:
        """Map displacement vectors (..., d_in) -> (..., d_out) (linear part only, no offset)."""
        return np.asarray(vectors, dtype=np.float64) @ self.matrix.T

    def apply_normal(self, normals) -> np.ndarray:
        """Map surface normals (..., d) of a square map: ``A^{-T} n``, renormalised to unit length.

        For a rigid transform this is the same as :meth:`apply_vector`; for a general affine map
        it keeps the normal perpendicular to the mapped surface.
        """
        if self.in_dim != self.out_dim:
            raise ValueError("normals can only be mapped by a square (d -> d) transform")
        inv_t = np.linalg.inv(self.matrix).T
        out = np.asarray(normals, dtype=np.float64) @ inv_t.T
        return out / np.linalg.norm(out, axis=-1, keepdims=True)

    def homogeneous(self) -> np.ndarray:
        """(d_out, d_in + 1) ``[A | b]``."""
        return np.concatenate([self.matrix, self.offset[:, None]], axis=1)


def fit_affine(src_points, dst_points, rtol: float = 1e-6) -> AffineTransform:
    """Least-squares affine map ``dst ~= A @ src + b`` (module docstring).

    Args:
      src_points: (n, d_in), d_in in {2, 3}: e.g. image pixels (u, v), or camera-frame points.
      dst_points: (n, d_out), d_out in {2, 3}: the same points in the robot frame.
      rtol: the source points are refused as degenerate when the smallest singular value of the
        centred (n, d_in) source matrix is below ``rtol`` times the largest (collinear 2D points;
        coplanar 3D points).
    Returns: :class:`AffineTransform` with the fit's RMS and max residual.
    Raises: ValueError for n < 4, mismatched shapes, non-finite values, or degenerate points.
    """
    try:
        src = np.asarray(src_points, dtype=np.float64)
        dst = np.asarray(dst_points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("the points must be arrays of numbers") from None
    if src.ndim != 2 or src.shape[1] not in (2, 3):
        raise ValueError(f"src_points must be (n, 2) or (n, 3), got {src.shape}")
    if dst.ndim != 2 or dst.shape[1] not in (2, 3):
        raise ValueError(f"dst_points must be (n, 2) or (n, 3), got {dst.shape}")
    n, d_in = src.shape
    if dst.shape[0] != n:
        raise ValueError(f"got {n} source points but {dst.shape[0]} destination points")
    if n < MIN_POINTS:
        raise ValueError(f"need at least {MIN_POINTS} point pairs for the affine fit, got {n}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("point coordinates must be finite")
    centred = src - src.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0.0 or sv[-1] < rtol * sv[0]:
        what = "collinear (or coincident)" if d_in == 2 else "coplanar (or collinear)"
        raise ValueError(
            f"the {d_in}D source points are {what}: an affine map from them is not determined "
            f"(singular values {np.array2string(sv, precision=3)}); use points spread over "
            f"{'the image' if d_in == 2 else 'different heights/depths'}")
    design = np.concatenate([src, np.ones((n, 1))], axis=1)      # (n, d_in + 1)
    sol, *_ = np.linalg.lstsq(design, dst, rcond=None)           # (d_in + 1, d_out)
    matrix, offset = sol[:d_in].T.copy(), sol[d_in].copy()
    err = np.linalg.norm(design @ sol - dst, axis=1)
    return AffineTransform(matrix=matrix, offset=offset,
                           rms_residual=float(np.sqrt(np.mean(err ** 2))),
                           max_residual=float(err.max()), num_points=n)


def fit_camera_to_robot(image_points, depths, intrinsics, robot_points,
                        rtol: float = 1e-6) -> AffineTransform:
    """Fit the camera-frame -> robot-frame map used by ``plan_robot_grasp``.

    Args:
      image_points: (n, 2) pixels (u, v) (x right, y down) of the reference points.
      depths: (n,) their depth (camera z, same units as the camera frame, e.g. metres).
      intrinsics: :class:`~mtgrasp_jax.runtime.depth.CameraIntrinsics`.
      robot_points: (n, 3) the same points in the robot frame.
    Returns: a 3D -> 3D :class:`AffineTransform` (camera frame -> robot frame). The reference
      points must not be coplanar in 3D (e.g. not all on the table).
    Raises: ValueError for non-numeric or mismatched arrays, non-finite pixels, depths that are
      not positive and finite, and everything :func:`fit_affine` refuses.
    """
    from mtgrasp_jax.runtime.depth import CameraIntrinsics, backproject

    if not isinstance(intrinsics, CameraIntrinsics):
        raise TypeError(f"intrinsics must be a CameraIntrinsics, got {type(intrinsics).__name__}")
    try:
        uv = np.asarray(image_points, dtype=np.float64)
        z = np.asarray(depths, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("image_points and depths must be arrays of numbers") from None
    if uv.ndim != 2 or uv.shape[1] != 2 or z.shape != (uv.shape[0],):
        raise ValueError(f"image_points must be (n, 2) and depths (n,), got {uv.shape}, {z.shape}")
    if not np.all(np.isfinite(uv)):
        raise ValueError("image_points must be finite")
    if not np.all(np.isfinite(z) & (z > 0)):
        raise ValueError(f"depths must be positive and finite (camera z), got "
                         f"{np.array2string(z, precision=4)}")
    cam = backproject(uv[:, 0], uv[:, 1], z, intrinsics)
    return fit_affine(cam, robot_points, rtol=rtol)
