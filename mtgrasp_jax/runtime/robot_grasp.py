"""From detections and a depth image to one robot grasp: the runtime's single entry point.

:func:`plan_robot_grasp` chains the runtime's steps (the paper's grasping procedure):

1. the manipulation relationship tree from the detections' relation probabilities
   (:mod:`~mtgrasp_jax.runtime.relation_tree`);
2. the object to grasp next for the target (:mod:`~mtgrasp_jax.runtime.planning`);
3. that object's grasp: among its top-``top_n`` candidates by score, the one closest to its box
   centre (:mod:`~mtgrasp_jax.runtime.grasp_selection`);
4. the grasp point: the minimum-depth valid pixel inside the grasp rectangle; the surface normal
   around it (:mod:`~mtgrasp_jax.runtime.depth`);
5. everything mapped from the camera frame to the robot frame by a 3D affine transform
   (:func:`~mtgrasp_jax.runtime.calibration.fit_camera_to_robot`).

The RGB image is not needed once the detections exist: the caller runs the network (or an
exported model) in front. The depth image must be registered to the image the detections'
pixels refer to (same size, same pixels): its size is checked against the image's
(``image_size=``, or ``Detections.image_size``), and a depth of another size is refused unless
``depth_intrinsics=`` gives the depth image's own intrinsics (same viewpoint, e.g. the registered
depth at another resolution), in which case the code maps between the two.

NumPy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mtgrasp_jax.runtime.calibration import AffineTransform
from mtgrasp_jax.runtime.depth import (
    CameraIntrinsics,
    backproject,
    check_depth,
    depth_pixels_in_image,
    grasp_point,
    mean_normal,
    valid_depth,
)
from mtgrasp_jax.runtime.detections import Detections
from mtgrasp_jax.runtime.grasp_selection import select_grasps
from mtgrasp_jax.runtime.planning import next_object, resolve_target
from mtgrasp_jax.runtime.relation_tree import RelationTree, tree_from_detections


@dataclass(frozen=True)
class RobotGrasp:
    """One grasp for the robot, in the robot frame (the transform's destination frame).

    Attributes:
      position: (3,) the grasp point (the rectangle's closest-to-camera surface point).
      approach: (3,) unit: the direction the gripper moves along to reach the object, i.e. *into*
        the surface: minus ``surface_normal``.
      surface_normal: (3,) unit: the mean outward surface normal around the grasp point (pointing
        toward the camera side).
      closing: (3,) unit: the direction the fingers close along: the rectangle's width direction
        (theta, p1 -> p2 of :mod:`mtgrasp_jax.geometry.grasps`) mapped to the robot frame and made
        perpendicular to ``approach``. Its sign is arbitrary for a parallel gripper.
      width: the opening width the gripper needs, robot units: the rectangle's width measured
        between its two width end points mapped to the robot frame (at least the fronto-parallel
        width at the grasp depth; module :func:`plan_robot_grasp`).
      object_index: the detection grasped; class_id, class_name, score: its class and score.
      is_target: whether it is the target itself (else it is cleared out of the way).
      target_index: the target's detection index, or None when the target is not detected.
      reason: why this object, in words (from :func:`~mtgrasp_jax.runtime.planning.next_object`).
      grasp: (5,) the chosen image grasp rectangle ``(cx, cy, w, h, theta_deg)``, pixels.
      grasp_index: its index among the object's candidates.
      pixel: (2,) ``(u, v)`` of the grasp point in the depth image; depth: its depth (camera z).
      camera_position: (3,) the grasp point in the camera frame.
      depth_fallback: True when no valid depth lay inside the rectangle and the nearest valid
        pixel was used instead (``on_missing_depth="nearest"``).
    """

    position: np.ndarray
    approach: np.ndarray
    surface_normal: np.ndarray
    closing: np.ndarray
    width: float
    object_index: int
    class_id: int
    class_name: str
    score: float
    is_target: bool
    target_index: int | None
    reason: str
    grasp: np.ndarray
    grasp_index: int
    pixel: np.ndarray
    depth: float
    camera_position: np.ndarray
    depth_fallback: bool = False

    def __str__(self) -> str:
        f = lambda a: np.array2string(np.asarray(a), precision=3, suppress_small=True)
        return (f"grasp object {self.object_index} {self.class_name} ({self.score:.2f})"
                f"{' [target]' if self.is_target else ''} at {f(self.position)}, approach "
                f"{f(self.approach)}, closing {f(self.closing)}, width {self.width:.4g}: "
                f"{self.reason}")


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"degenerate direction {v}")
    return v / n


def _ray_plane(u, v, intrinsics: CameraIntrinsics, point, normal) -> np.ndarray | None:
    """Where the camera ray through pixel (u, v) meets the plane (point, normal); None if it
    grazes the plane (angle under ~5 degrees) or meets it behind the camera."""
    ray = backproject(u, v, 1.0, intrinsics)
    denom = float(np.dot(normal, ray))
    if abs(denom) < 0.087 * np.linalg.norm(ray):
        return None
    s = float(np.dot(normal, point)) / denom
    return ray * s if s > 0 else None


def _check_principal_point(name: str, k: CameraIntrinsics | None, size, what: str) -> None:
    """ValueError when the principal point of ``k`` lies outside a (H, W) image (None: skip)."""
    if k is None or size is None:
        return
    h, w = size
    if not (k.cx <= w and k.cy <= h):
        raise ValueError(
            f"{name}: the principal point ({k.cx:g}, {k.cy:g}) lies outside the {w}x{h} {what}; "
            "are they the intrinsics of another resolution?")


@dataclass(frozen=True)
class GraspOptions:
    """How :func:`plan_robot_grasp` plans, for one robot cell (the simulator's are
    ``sim.episode.RUNTIME_OPTIONS``; ``demo.py`` builds its own).

    Attributes:
      top_n: grasp candidates by score that compete on distance to the box centre.
      normal_radius: window radius (pixels) of the mean surface normal.
      max_depth_jump: skip normal triangles across depth jumps larger than this (depth units);
        None keeps all. Set it (e.g. 1 cm) when grasp points lie near object edges.
      depth_tolerance: depth band above the minimum treated as equal when picking the grasp
        point (ties go to the pixel nearest the rectangle centre).
      on_missing_depth: ``"raise"`` or ``"nearest"`` (see
        :func:`~mtgrasp_jax.runtime.depth.grasp_point`).
      combine: how the relationship tree combines the two directions of a pair
        (:func:`~mtgrasp_jax.runtime.relation_tree.tree_from_detections`), when no tree is given.
      image_size: ``(H, W)`` of the image the detections refer to (None:
        ``detections.image_size``); without ``depth_intrinsics`` the depth must have this size,
        and it must be known.
      depth_intrinsics: the depth image's own intrinsics, for a depth seen from the image's
        viewpoint but not registered pixel for pixel to it (another resolution): the grasp
        rectangle is then found through :func:`~mtgrasp_jax.runtime.depth.depth_pixels_in_image`
        and the grasp point back-projected with these; any depth size is accepted.
    """

    top_n: int = 3
    normal_radius: int = 5
    max_depth_jump: float | None = None
    depth_tolerance: float = 0.0
    on_missing_depth: str = "raise"
    combine: str = "average"
    image_size: tuple[int, int] | None = None
    depth_intrinsics: CameraIntrinsics | None = None


def plan_robot_grasp(detections: Detections, depth, intrinsics: CameraIntrinsics,
                     transform: AffineTransform, target=None, *,
                     target_index: int | None = None, tree: RelationTree | None = None,
                     options: GraspOptions = GraspOptions()) -> RobotGrasp:
    """Plan the next robot grasp on the way to ``target``.

    Args:
      detections: the network's detections of the image (original-image pixels).
      depth: (H, W) float depth image registered to that image (camera z; zeros/NaN missing;
        :func:`~mtgrasp_jax.runtime.depth.check_depth` for what is refused).
      intrinsics: the pinhole intrinsics (pixels) of the image the detections refer to (and of
        the depth image, registered to it).
      transform: camera frame -> robot frame, 3D -> 3D (from
        :func:`~mtgrasp_jax.runtime.calibration.fit_camera_to_robot`).
      target: class id (int) or class name (str) of the target; None = clear the scene (the
        highest-scoring free object). ``target_index=`` gives a detection index instead.
      tree: a precomputed relationship tree of ``detections`` (else built with
        ``options.combine``).
      options: :class:`GraspOptions`.
    Returns: :class:`RobotGrasp`.
    Raises: ValueError when there is no object, the chosen object has no valid grasp candidate,
      the depth is missing around the grasp or refused (a bool or integer array, not (H, W), no
      valid pixel, another size than the image), the image size is unknown, a principal point
      lies outside its image (intrinsics of another resolution?), or the transform is not
      3D -> 3D.

    Width: the rectangle's width end points ``c +- (w/2) u`` (u = (cos theta, sin theta)) are
    back-projected onto the surface plane through the grasp point (the estimated normal), and,
    fronto-parallel, at the grasp point's depth; both pairs are mapped to the robot frame and the
    larger distance is the width (so the opening is never below w at the grasp depth).
    """
    o = options
    d = _checked_depth(detections, depth, intrinsics, transform, o)
    if len(detections) == 0:
        raise ValueError("no detections: nothing to grasp")
    if tree is None:
        tree = tree_from_detections(detections, combine=o.combine)
    step = next_object(tree, target, target_index=target_index)
    t_idx = resolve_target(tree, target, target_index=target_index)
    i = step.index
    gidx, chosen = select_grasps(detections.grasps[i:i + 1], detections.grasp_scores[i:i + 1],
                                 detections.boxes[i:i + 1], top_n=o.top_n,
                                 valid=detections.grasp_valid[i:i + 1])
    if gidx[0] < 0:
        raise ValueError(f"object {detections.label(i)} has no valid grasp candidate")
    g = chosen[0]

    kd = intrinsics if o.depth_intrinsics is None else o.depth_intrinsics
    coords = (None if o.depth_intrinsics is None
              else depth_pixels_in_image(d.shape, kd, intrinsics))
    gp = grasp_point(d, g, tolerance=o.depth_tolerance, on_missing=o.on_missing_depth,
                     image_coords=coords)
    p_cam = backproject(gp.u, gp.v, gp.depth, kd)
    n_cam = mean_normal(d, kd, gp.u, gp.v, radius=o.normal_radius,
                        max_depth_jump=o.max_depth_jump)
    width, normal, closing = _gripper_frame(g, gp.depth, p_cam, n_cam, intrinsics, transform)
    cid = int(detections.classes[i])
    return RobotGrasp(
        position=transform.apply(p_cam), approach=-normal, surface_normal=normal,
        closing=closing, width=width, object_index=i, class_id=cid,
        class_name=detections.class_names[cid], score=float(detections.scores[i]),
        is_target=(t_idx is not None and i == t_idx), target_index=t_idx, reason=step.reason,
        grasp=g.copy(), grasp_index=int(gidx[0]), pixel=np.array([gp.u, gp.v]),
        depth=gp.depth, camera_position=p_cam, depth_fallback=gp.fallback)


def _checked_depth(detections: Detections, depth, intrinsics, transform, o: GraspOptions):
    """The depth image as checked float (H, W) (``depth.check_depth`` against the image size
    unless ``o.depth_intrinsics``); TypeError / ValueError for the inputs
    :func:`plan_robot_grasp` refuses."""
    for name, k in (("intrinsics", intrinsics), ("depth_intrinsics", o.depth_intrinsics)):
        if k is not None and not isinstance(k, CameraIntrinsics):
            raise TypeError(f"{name} must be a CameraIntrinsics, got {type(k).__name__}")
    if not isinstance(transform, AffineTransform):
        raise TypeError(f"transform must be an AffineTransform, got {type(transform).__name__}")
    size = detections.image_size if o.image_size is None else o.image_size
    if size is not None:
        size = np.asarray(size).reshape(-1)
        if size.shape != (2,) or not np.all(size > 0):
            raise ValueError(f"image_size must be (H, W), got {o.image_size!r}")
        size = (int(size[0]), int(size[1]))
    if o.depth_intrinsics is None:
        if size is None:
            raise ValueError(
                "the size of the image the detections refer to is unknown: pass image_size=(H, W) "
                "in GraspOptions so that the depth image can be checked against it")
        d = check_depth(depth, size)
    else:
        d = check_depth(depth)
    _check_principal_point("intrinsics", intrinsics, size, "image")
    _check_principal_point("depth_intrinsics", o.depth_intrinsics, d.shape, "depth image")
    if not valid_depth(d).any():
        raise ValueError("the depth image has no valid pixel (all zero, negative or NaN)")
    if transform.in_dim != 3 or transform.out_dim != 3:
        raise ValueError(
            f"transform must map the 3D camera frame to the 3D robot frame, got "
            f"{transform.in_dim}D -> {transform.out_dim}D; fit it with fit_camera_to_robot")
    return d


def _gripper_frame(g, depth: float, p_cam, n_cam, intrinsics: CameraIntrinsics,
                   transform: AffineTransform):
    """The opening width, the robot-frame surface normal and the closing direction of the
    image grasp ``g`` (5,) whose grasp point ``p_cam`` (3,) at ``depth`` has the camera-frame
    normal ``n_cam`` (:func:`plan_robot_grasp`'s "Width")."""
    th = np.radians(g[4])
    du = 0.5 * g[2] * np.array([np.cos(th), np.sin(th)])
    ends_px = np.stack([g[:2] - du, g[:2] + du])                 # (2, 2) p1-side, p2-side
    flat = backproject(ends_px[:, 0], ends_px[:, 1], depth, intrinsics)  # (2, 3)
    on_plane = [_ray_plane(e[0], e[1], intrinsics, p_cam, n_cam) for e in ends_px]
    flat_r = transform.apply(flat)
    width = float(np.linalg.norm(flat_r[1] - flat_r[0]))
    ends_r = flat_r
    if all(e is not None for e in on_plane):
        plane_r = transform.apply(np.stack(on_plane))
        plane_w = float(np.linalg.norm(plane_r[1] - plane_r[0]))
        if plane_w >= width:
            width, ends_r = plane_w, plane_r

    normal = transform.apply_normal(n_cam)
    approach = -normal
    closing = ends_r[1] - ends_r[0]
    closing = closing - np.dot(closing, approach) * approach
    try:
        closing = _unit(closing)
    except ValueError:  # width direction along the approach: fall back to the flat direction
        closing = _unit(transform.apply_vector(flat[1] - flat[0]))
    return width, normal, closing
