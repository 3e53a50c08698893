"""End to end: detections of a small stack + a synthetic depth image -> a robot grasp."""

import numpy as np
import pytest

from mtgrasp_jax.labels import CHILD, NONE, PARENT
from mtgrasp_jax.runtime import (
    CameraIntrinsics,
    Detections,
    PaddedOutputs,
    fit_affine,
    fit_camera_to_robot,
    plan_robot_grasp,
    project,
)

K = CameraIntrinsics(fx=300.0, fy=300.0, cx=79.5, cy=59.5)
H, W = 120, 160
NAMES = ("__background__", "box", "book", "apple")
# camera looking straight down: camera x -> robot x, camera y -> robot -y, camera z -> robot -z
ROT = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
OFF = np.array([0.5, 0.0, 1.2])


def scene():
    """Book (object 1) on the table, box (object 0) on the book, apple (2) alone on the table."""
    depth = np.full((H, W), 1.0)
    depth[30:90, 30:110] = 0.95        # book top
    depth[45:75, 55:85] = 0.85         # box top
    depth[90:110, 120:140] = 0.93      # apple (flat-topped, for the test)
    rng = np.random.default_rng(0)
    holes = rng.uniform(size=depth.shape) < 0.05
    depth[holes] = np.where(rng.uniform(size=holes.sum()) < 0.5, 0.0, np.nan)
    boxes = np.array([[55, 45, 84, 74], [30, 30, 109, 89], [120, 90, 139, 109.0]])
    # candidates per object, in score order; for the box, the 2nd is the closest to the centre
    grasps = np.array([
        [[60, 50, 36, 8, 0], [70, 59.5, 36, 8, 0], [80, 70, 36, 8, 0], [69, 59, 36, 8, 0]],
        [[40, 60, 90, 10, 90], [70, 60, 90, 10, 0], [70, 40, 90, 10, 0], [0, 0, 1, 1, 0]],
        [[130, 100, 24, 6, 0]] * 4,
    ], dtype=float)
    gscores = np.array([[0.9, 0.8, 0.7, 0.1], [0.9, 0.8, 0.7, 0.6], [0.9, 0.8, 0.7, 0.6]])
    rel = np.zeros((3, 3, 3))
    rel[..., NONE] = 1.0
    rel[1, 0] = 0.05
    rel[1, 0, PARENT] = 0.9            # 1 is the parent of 0: 0 lies on 1
    rel[0, 1] = 0.05
    rel[0, 1, CHILD] = 0.9
    det = Detections(boxes=boxes, classes=[1, 2, 3], scores=[0.95, 0.9, 0.8], grasps=grasps,
                     grasp_scores=gscores, relation_probs=rel, class_names=NAMES,
                     image_size=(H, W))
    return det, depth


def transform():
    rng = np.random.default_rng(1)
    cam = np.concatenate([rng.uniform(-0.2, 0.2, (6, 2)), rng.uniform(0.8, 1.1, (6, 1))], 1)
    uv = project(cam, K)
    return fit_camera_to_robot(uv, cam[:, 2], K, cam @ ROT.T + OFF)


def test_target_under_box_grasps_box_first():
    det, depth = scene()
    t = transform()
    g = plan_robot_grasp(det, depth, K, t, "book")
    assert g.object_index == 0 and g.class_name == "box" and not g.is_target
    assert g.target_index == 1 and "covered" in g.reason
    assert g.grasp_index == 1                          # top-3 by score, closest to the centre
    # independent check of the position: box top (camera z = 0.85) -> robot z = 1.2 - 0.85
    assert g.depth == pytest.approx(0.85)
    assert g.position[2] == pytest.approx(1.2 - 0.85)
    expected_xy = [(g.pixel[0] - K.cx) * 0.85 / K.fx + 0.5, -(g.pixel[1] - K.cy) * 0.85 / K.fy]
    np.testing.assert_allclose(g.position[:2], expected_xy, atol=1e-9)
    assert 55 <= g.pixel[0] <= 85 and 45 <= g.pixel[1] <= 75
    # straight down onto a flat top; fingers close along image x = robot x
    np.testing.assert_allclose(g.approach, [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(g.surface_normal, [0, 0, 1], atol=1e-6)
    assert abs(g.closing[0]) == pytest.approx(1.0, abs=1e-6)
    assert abs(np.dot(g.closing, g.approach)) < 1e-9
    # opening = 36 px at 0.85 m with f = 300 px
    assert g.width == pytest.approx(36 * 0.85 / 300, rel=1e-6)
    assert "box" in str(g)


def test_then_the_target_and_other_targets():
    det, depth = scene()
    t = transform()
    keep = [1, 2]                                    # the box has been removed
    g = plan_robot_grasp(det.subset(keep), depth, K, t, "book")
    assert g.is_target and g.class_name == "book"
    assert g.depth == pytest.approx(0.85)            # its rectangle still sees the old box
    g = plan_robot_grasp(det, depth, K, t, target_index=2)
    assert g.is_target and g.class_name == "apple" and g.depth == pytest.approx(0.93)
    g = plan_robot_grasp(det, depth, K, t, "box")
    assert g.is_target and g.object_index == 0
    g = plan_robot_grasp(det, depth, K, t, 3)  # a class id: 3 = apple
    assert g.object_index == 2


def test_theta_90_closes_along_robot_y_and_tilted_transform():
    det, depth = scene()
    # an arbitrary rotation + translation instead of the top-down one
    a = np.radians(30)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) @ ROT
    rng = np.random.default_rng(2)
    cam = np.concatenate([rng.uniform(-0.2, 0.2, (8, 2)), rng.uniform(0.8, 1.1, (8, 1))], 1)
    t = fit_camera_to_robot(project(cam, K), cam[:, 2], K, cam @ rot.T + OFF)
    det.grasps[0, :, 4] = 90.0                       # close along image y
    g = plan_robot_grasp(det, depth, K, t, target_index=0)
    np.testing.assert_allclose(abs(np.dot(g.closing, rot @ [0, 1, 0])), 1.0, atol=1e-6)
    np.testing.assert_allclose(g.approach, rot @ [0, 0, 1], atol=1e-6)


def test_errors():
    det, depth = scene()
    t2d = fit_affine(np.array([[0, 0], [1, 0], [0, 1], [1, 1.0]]),
                     np.array([[0, 0], [1, 0], [0, 1], [1, 1.0]]))
    with pytest.raises(ValueError, match="3D"):
        plan_robot_grasp(det, depth, K, t2d, "box")
    det.grasp_valid[0] = False
    with pytest.raises(ValueError, match="no valid grasp"):
        plan_robot_grasp(det, depth, K, transform(), "box")


def test_detections_from_padded():
    det, _ = scene()
    m = 5                                            # padded slots: 3 real, 2 padding
    pad = lambda a, fill=0.0: np.concatenate(
        [np.asarray(a, float), np.full((m - len(a),) + np.shape(a)[1:], fill)])
    rel = np.full((m, m, 3), np.nan)
    rel[:3, :3] = det.relation_probs
    scores = pad(det.scores)
    scores[2] = 0.3                                  # below the threshold
    d = Detections.from_padded(PaddedOutputs(
        boxes=pad(det.boxes) * 2.0, classes=pad(det.classes, -1).astype(int), scores=scores,
        valid=np.arange(m) < 3, grasps=pad(det.grasps) * [2, 2, 2, 2, 1],
        grasp_scores=pad(det.grasp_scores), relation_probs=rel), class_names=NAMES,
        score_threshold=0.5, image_scale=2.0)
    assert len(d) == 2 and d.classes.tolist() == [1, 2]
    np.testing.assert_allclose(d.boxes, det.boxes[:2])
    np.testing.assert_allclose(d.grasps, det.grasps[:2])
    np.testing.assert_allclose(d.relation_probs, det.relation_probs[:2, :2])
    assert d.label(0) == "0 box (0.95)"
    with pytest.raises(ValueError, match="relation_probs"):
        Detections(det.boxes, det.classes, det.scores, det.grasps, det.grasp_scores,
                   det.relation_probs[:2], NAMES)
