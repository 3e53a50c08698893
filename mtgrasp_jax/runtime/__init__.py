"""The robot side, in NumPy only: no JAX, no Flax, no model code.

A robot process imports this with an exported model and no JAX (a test checks the imports).
Modules:

* :mod:`.detections`: :class:`Detections`, the network's output for one image;
* :mod:`.grasp_selection`: one grasp per object (top-N by score, closest to the box centre);
* :mod:`.relation_tree`: the manipulation relationship tree from pairwise relation probabilities;
* :mod:`.planning`: what to grasp next for a target, and the whole grasp order;
* :mod:`.calibration`: least-squares affine maps (image / camera frame -> robot frame);
* :mod:`.depth`: intrinsics, back-projection, the grasp point, surface normals;
* :mod:`.robot_grasp`: :func:`plan_robot_grasp`, detections + depth -> :class:`RobotGrasp`
  (its settings: :class:`GraspOptions`).
"""

from mtgrasp_jax.runtime.calibration import AffineTransform, fit_affine, fit_camera_to_robot
from mtgrasp_jax.runtime.depth import (
    CameraIntrinsics,
    GraspPoint,
    backproject,
    grasp_point,
    mean_normal,
    project,
    surface_normals,
)
from mtgrasp_jax.runtime.detections import Detections, PaddedOutputs
from mtgrasp_jax.runtime.grasp_selection import select_detection_grasps, select_grasps
from mtgrasp_jax.runtime.planning import PlanStep, grasp_order, next_object, resolve_target
from mtgrasp_jax.runtime.relation_tree import (
    DroppedEdge,
    Edge,
    RelationTree,
    build_relation_tree,
    combine_directions,
    tree_from_detections,
)
from mtgrasp_jax.runtime.robot_grasp import GraspOptions, RobotGrasp, plan_robot_grasp

__all__ = [
    "AffineTransform", "CameraIntrinsics", "Detections", "DroppedEdge", "Edge", "GraspOptions",
    "GraspPoint", "PaddedOutputs", "PlanStep", "RelationTree", "RobotGrasp", "backproject",
    "build_relation_tree", "combine_directions", "fit_affine", "fit_camera_to_robot",
    "grasp_order", "grasp_point", "mean_normal", "next_object", "plan_robot_grasp", "project",
    "resolve_target", "select_detection_grasps", "select_grasps", "surface_normals",
    "tree_from_detections",
]
