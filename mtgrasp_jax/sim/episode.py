"""One closed-loop episode: observe, detect, plan, grasp one object, until the target is held.

Each step renders RGB-D from the fixed camera, gets detections from a perceiver
(:mod:`.perception`), plans with the NumPy runtime exactly as a robot process would
(``plan_robot_grasp``: the relationship tree, what to grasp next for the target, the grasp
point from depth, the camera -> robot map fitted from four reference points), and executes the
grasp with the simulated gripper (:mod:`.gripper`). A held object is put away.

The target is a class name (the class of the scene's target object): holding any object of that
class counts. Outcome of an episode (``EpisodeResult.cause``):

* ``success``: the target is held, and no grasp of the episode pulled an object from under
  another;
* ``wrong order``: a grasp lifted an object that something lay on (per the contacts just before
  it); the episode stops there;
* ``object knocked over``: a grasp knocked every object of the target class off the table; the
  episode stops there;
* otherwise the episode runs to ``max_steps`` steps (default: the number of objects + 3, a
  step being one observation and at most one grasp) and the cause is the last step's: ``missed
  detection`` when the target was not detected, ``grasp failed`` when the grasp lifted nothing
  (or no grasp could be planned), else ``step limit``.

Timings per step (wall seconds): ``render``, ``inference`` (perception), ``runtime``
(planning, with ``RUNTIME_OPTIONS``) and ``physics`` (executing the grasp and letting the scene
settle).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from mtgrasp_jax.runtime.calibration import fit_camera_to_robot
from mtgrasp_jax.runtime.robot_grasp import GraspOptions, plan_robot_grasp
from mtgrasp_jax.sim.annotate import annotate
from mtgrasp_jax.sim.camera import SimCamera, SimRenderer
from mtgrasp_jax.sim.gripper import execute_grasp
from mtgrasp_jax.sim.scenes import Scene

CAUSES = ("missed detection", "wrong order", "grasp failed", "object knocked over",
          "step limit")
# The runtime's options for the benchmark: a grasp point within 1 cm of the top nearest the
# rectangle's centre (not the rim of a tall object seen at an angle), normals not across 5 mm
# depth edges.
RUNTIME_OPTIONS = GraspOptions(depth_tolerance=0.01, max_depth_jump=0.005,
                               on_missing_depth="nearest")
# Four non-coplanar reference points (world = robot frame, metres) the camera sees.
REFERENCE_POINTS = np.array([[-0.15, -0.10, 0.0], [0.15, -0.10, 0.0], [0.0, 0.12, 0.0],
                             [0.05, 0.0, 0.12]])


def calibrate(camera: SimCamera):
    """The camera -> robot transform fitted from ``REFERENCE_POINTS``: their pixels and depths
    as the camera sees them (pixel centres, runtime convention) and their robot coordinates."""
    k = camera.intrinsics()
    uv, z = camera.project(REFERENCE_POINTS)
    return fit_camera_to_robot(uv - 0.5, z, k, REFERENCE_POINTS)


@dataclass
class StepRecord:
    """One step: what was planned and what happened (world object indices)."""

    detections: int
    target_detected: bool
    planned_class: str | None = None
    planned_is_target: bool = False
    reason: str = ""
    held: int | None = None
    held_class: str | None = None
    wrong_order: bool = False
    moved: list = field(default_factory=list)
    fell: list = field(default_factory=list)
    error: str | None = None
    times: dict = field(default_factory=dict)


@dataclass
class EpisodeResult:
    kind: str
    seed: int
    index: int
    target_class: str
    num_objects: int
    success: bool
    cause: str
    steps: list
    frames: list = field(default_factory=list)   # (rgb, detections, RobotGrasp | None)

    def to_json(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("frames", "steps")}
        d["steps"] = [asdict(s) for s in self.steps]
        return d


def run_episode(scene: Scene, perceive, max_steps: int | None = None,
                keep_frames: bool = False) -> EpisodeResult:
    """Run one episode on ``scene`` with ``perceive(rgb, depth, labels) -> Detections``."""
    world = scene.build()
    camera = SimCamera.default()
    k = camera.intrinsics()
    transform = calibrate(camera)
    target_class = scene.objects[scene.target].cls
    limit = max_steps or len(scene.objects) + 3
    steps: list[StepRecord] = []
    frames = []
    success, cause = False, "step limit"
    renderer = SimRenderer(world, camera)
    try:
        for _ in range(limit):
            t0 = time.perf_counter()
            rgb, depth, seg = renderer.observe()
            labels = annotate(world, camera, seg, depth)
            t1 = time.perf_counter()
            det = perceive(rgb, depth, labels)
            t2 = time.perf_counter()
            present = [int(c) for c, o in zip(labels.classes, labels.objects, strict=True)
                       if world.objects[o].cls == target_class]
            rec = StepRecord(detections=len(det),
                             target_detected=target_class in
                             {det.class_name(i) for i in range(len(det))})
            steps.append(rec)
            grasp = None
            try:
                grasp = plan_robot_grasp(det, depth, k, transform, target=target_class,
                                         options=replace(RUNTIME_OPTIONS,
                                                         image_size=rgb.shape[:2]))
            except ValueError as e:
                rec.error = str(e)
            t3 = time.perf_counter()
            rec.times = {"render": t1 - t0, "inference": t2 - t1, "runtime": t3 - t2}
            if keep_frames:
                frames.append((rgb, det, grasp))
            if grasp is None:
                rec.times["physics"] = 0.0
                cause = "missed detection" if not rec.target_detected else "grasp failed"
                if len(det) == 0 and not present:
                    break
                continue
            rec.planned_class, rec.planned_is_target = grasp.class_name, bool(grasp.is_target)
            rec.reason = grasp.reason
            under = {lo for lo, _ in labels.pairs}
            out = execute_grasp(world, grasp)
            rec.times["physics"] = time.perf_counter() - t3
            rec.held = out.held
            rec.moved, rec.fell = sorted(set(out.moved) | set(out.moved_after)), out.fell
            if out.held is not None:
                rec.held_class = scene.objects[out.held].cls
                rec.wrong_order = out.held in under
            if rec.wrong_order:
                cause = "wrong order"
                break
            if rec.held_class == target_class:
                success, cause = True, "success"
                break
            left = [i for i in world.active() if world.objects[i].cls == target_class]
            if not left or all(world.fallen(i) for i in left):
                cause = "object knocked over"
                break
            if out.held is None:
                cause = "grasp failed"
            elif not rec.target_detected:
                cause = "missed detection"
            else:
                cause = "step limit"
    finally:
        renderer.close()
    return EpisodeResult(scene.kind, scene.seed, scene.index, target_class, len(scene.objects),
                         success, cause, steps, frames)
