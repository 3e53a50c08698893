"""The fixed RGB-D camera: intrinsics, pose, projection, and rendering RGB, depth, segmentation.

Frames:

* **camera frame** (the runtime's, OpenCV's): origin at the optical centre, x right, y down in
  the image, z forward (depth = camera z, metres). MuJoCo's own camera frame (x right, y up,
  looking along -z) is this one with y and z negated.
* **pixels**: label coordinates are the project's continuous pixels (docs/conventions.md: pixel
  column c covers [c, c + 1)), so a point projects to ``u = fx x / z + W / 2``. The runtime reads
  depth pixels at their centres ``(u, v) = (c, r)``, so the intrinsics it gets
  (:meth:`SimCamera.intrinsics`) have the principal point ``(W / 2 - 0.5, H / 2 - 0.5)``.

Rendered images are (H, W) row 0 at the top; depth is float32 camera z in metres (0 where
nothing was hit); segmentation maps each pixel to an object index (-1: table, gripper, nothing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mtgrasp_jax.runtime.depth import CameraIntrinsics
from mtgrasp_jax.sim import world as W
from mtgrasp_jax.sim.gl import open_renderer

MJ_TO_CV = np.diag([1.0, -1.0, -1.0])    # MuJoCo camera axes -> OpenCV camera axes


@dataclass(frozen=True)
class SimCamera:
    """The pinhole camera: image ``size`` (H, W), vertical field of view ``fovy`` (degrees),
    ``position`` (3,) in the world frame and ``rotation`` (3, 3) camera (OpenCV) -> world."""

    size: tuple[int, int]
    fovy: float
    position: np.ndarray
    rotation: np.ndarray

    @classmethod
    def default(cls) -> SimCamera:
        return cls(W.IMAGE_SIZE, W.CAMERA_FOVY, np.asarray(W.CAMERA_POS, float),
                   W.look_at(W.CAMERA_POS, W.CAMERA_TARGET) @ MJ_TO_CV)

    @property
    def focal(self) -> float:
        """Focal length in pixels (square pixels: fx = fy)."""
        return 0.5 * self.size[0] / np.tan(np.radians(self.fovy) / 2)

    def intrinsics(self) -> CameraIntrinsics:
        """The runtime's intrinsics (pixel centres at integer coordinates; module docstring)."""
        h, w = self.size
        return CameraIntrinsics(fx=self.focal, fy=self.focal, cx=w / 2 - 0.5, cy=h / 2 - 0.5)

    def world_to_camera(self, points) -> np.ndarray:
        """(..., 3) world points -> camera frame (OpenCV axes, metres)."""
        return (np.asarray(points, float) - self.position) @ self.rotation

    def camera_to_world(self, points) -> np.ndarray:
        return np.asarray(points, float) @ self.rotation.T + self.position

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(..., 3) world points -> ((..., 2) continuous label pixels (u, v), (...,) depth z)."""
        p = self.world_to_camera(points)
        z = p[..., 2]
        h, w = self.size
        uv = np.stack([self.focal * p[..., 0] / z + w / 2, self.focal * p[..., 1] / z + h / 2], -1)
        return uv, z


class SimRenderer:
    """Offscreen renderer of a :class:`~mtgrasp_jax.sim.world.World` through the fixed camera.

    Call :meth:`close` (or use it as a context manager) when done."""

    def __init__(self, world: W.World, camera: SimCamera | None = None):
        self.world = world
        self.camera = camera or SimCamera.default()
        h, w = self.camera.size
        self._r = open_renderer(world.model, h, w)

    def rgbd(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 RGB and (H, W) float32 depth (camera z, metres; 0 = no hit)."""
        r = self._r
        r.update_scene(self.world.data, camera="rgbd")
        rgb = r.render().copy()
        r.enable_depth_rendering()
        r.update_scene(self.world.data, camera="rgbd")
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        depth[~np.isfinite(depth) | (depth > 10.0)] = 0.0
        return rgb, depth

    def segmentation(self) -> np.ndarray:
        """(H, W) int: the object index seen at each pixel, -1 for anything else."""
        r = self._r
        r.enable_segmentation_rendering()
        r.update_scene(self.world.data, camera="rgbd")
        seg = r.render()
        r.disable_segmentation_rendering()
        geom = seg[..., 0]
        is_geom = seg[..., 1] == int(self.world.mj.mjtObj.mjOBJ_GEOM)
        out = np.full(geom.shape, -1, np.int64)
        ok = is_geom & (geom >= 0)
        out[ok] = self.world.geom_object[geom[ok]]
        return out

    def close(self) -> None:
        if self._r is not None:
            self._r.close()
            self._r = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
