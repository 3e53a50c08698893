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
from mtgrasp_jax.sim.gl import CONTEXT_SIZE, gl_context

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

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(..., 3) world points -> ((..., 2) continuous label pixels (u, v), (...,) depth z)."""
        p = self.world_to_camera(points)
        z = p[..., 2]
        h, w = self.size
        uv = np.stack([self.focal * p[..., 0] / z + w / 2, self.focal * p[..., 1] / z + h / 2], -1)
        return uv, z


class SimRenderer:
    """Offscreen renderer of a :class:`~mtgrasp_jax.sim.world.World` through the fixed camera,
    on the process's shared GL context (:func:`~mtgrasp_jax.sim.gl.gl_context`).

    Call :meth:`close` (or use it as a context manager) when done."""

    def __init__(self, world: W.World, camera: SimCamera | None = None):
        self.world = world
        self.camera = camera or SimCamera.default()
        mj = world.mj
        self.mj = mj
        h, w = self.camera.size
        if h > CONTEXT_SIZE[0] or w > CONTEXT_SIZE[1]:
            raise ValueError(f"image {w}x{h} larger than the GL context {CONTEXT_SIZE[::-1]}")
        gl_context()
        self._ctx = mj.MjrContext(world.model, mj.mjtFontScale.mjFONTSCALE_100.value)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        self._ctx.readDepthMap = mj.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mj.MjvScene(world.model, maxgeom=2000)
        self._cam = mj.MjvCamera()
        self._cam.type = mj.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = mj.mj_name2id(world.model, mj.mjtObj.mjOBJ_CAMERA, "rgbd")
        self._opt = mj.MjvOption()
        self._rect = mj.MjrRect(0, 0, w, h)

    def _render(self, segment: bool) -> None:
        mj = self.mj
        gl_context()
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        mj.mjv_updateScene(self.world.model, self.world.data, self._opt, None, self._cam,
                           mj.mjtCatBit.mjCAT_ALL.value, self._scene)
        self._scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = segment
        self._scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = segment
        mj.mjr_render(self._rect, self._scene, self._ctx)

    def observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 RGB, (H, W) float32 depth (camera z, metres; 0 = no hit) and (H, W)
        int segmentation (the object index seen at each pixel, -1 for anything else): a lit
        pass for the RGB, one unlit segment pass for both the depth and the object ids."""
        h, w = self.camera.size
        rgb = np.empty((h, w, 3), np.uint8)
        self._render(False)
        self.mj.mjr_readPixels(rgb, None, self._rect, self._ctx)
        depth, seg = self.depth_segmentation()
        return np.flipud(rgb).copy(), depth, seg

    def rgbd(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 RGB and (H, W) float32 depth, as :meth:`observe`."""
        rgb, depth, _ = self.observe()
        return rgb, depth

    def segmentation(self) -> np.ndarray:
        """(H, W) int: the object index seen at each pixel, -1 for anything else."""
        return self.depth_segmentation()[1]

    def depth_segmentation(self) -> tuple[np.ndarray, np.ndarray]:
        """(depth, segmentation) of one unlit segment render: the depth buffer of the same
        geometry, and the object of each pixel's ID colour."""
        h, w = self.camera.size
        buf = np.empty((h, w, 3), np.uint8)
        raw = np.empty((h, w), np.float32)
        self._render(True)
        self.mj.mjr_readPixels(buf, raw, self._rect, self._ctx)
        m = self.world.model
        near = m.vis.map.znear * m.stat.extent
        far = m.vis.map.zfar * m.stat.extent
        # reversed z (mjDEPTH_ZEROFAR): buffer 1 at the near plane, 0 at the far one
        z = far * near / (near + raw.astype(np.float64) * (far - near))
        depth = np.flipud(z).astype(np.float32)
        depth[~np.isfinite(depth) | (depth >= 0.999 * far)] = 0.0
        b = np.flipud(buf).astype(np.int64)
        segid = b[..., 0] + (b[..., 1] << 8) + (b[..., 2] << 16)     # 0: background
        sc = self._scene
        lut = np.full(sc.ngeom + 2, -1, np.int64)
        geom_type = int(self.mj.mjtObj.mjOBJ_GEOM)
        for k in range(sc.ngeom):
            g = sc.geoms[k]
            if g.segid >= 0 and g.objtype == geom_type and g.objid >= 0:
                lut[g.segid + 1] = self.world.geom_object[g.objid]
        return depth, lut[np.clip(segid, 0, len(lut) - 1)]

    def close(self) -> None:
        if self._ctx is not None:
            gl_context()
            self._ctx.free()
            self._ctx = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
