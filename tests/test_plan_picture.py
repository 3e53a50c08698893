"""The plan picture (mtgrasp_jax/plan_picture.py) marks the target, the object to take now with
its grasp, and the order, where the evaluation picture (model_eval.draw_prediction) of the same
detections shows none of them.

The scene is built by hand: a disc lying on a bar, and a free ring; the target is the bar, so
the plan takes the disc now, then the bar. Every expected pixel is computed here from the boxes
and grasps (theta = 0: the opening edges are the horizontal sides of the rectangle)."""

import numpy as np
import pytest

from mtgrasp_jax.evaluation.model_eval import draw_prediction
from mtgrasp_jax.labels import CHILD, NONE, PARENT, SYNTHETIC_CLASSES
from mtgrasp_jax.plan_picture import (
    BADGE_RADIUS,
    NEXT_COLOUR,
    NEXT_PAD,
    NEXT_THICKNESS,
    ORDER_COLOUR,
    TARGET_COLOUR,
    TARGET_PAD,
    TARGET_THICKNESS,
    chosen_grasp,
    draw_plan,
)
from mtgrasp_jax.runtime import (
    Detections,
    grasp_order,
    next_object,
    resolve_target,
    tree_from_detections,
)
from mtgrasp_jax.viz import object_colour

BAR, DISC, RING = (SYNTHETIC_CLASSES.index(n) for n in ("bar", "disc", "ring"))
BOXES = np.array([[40, 40, 160, 120],      # 0 bar
                  [100, 80, 200, 180],     # 1 disc, lies on the bar
                  [220, 200, 300, 300]],   # 2 ring, free
                 float)
GRASP_W, GRASP_H = 40.0, 12.0


def _detections(scale=1.0):
    n = len(BOXES)
    centres = 0.5 * (BOXES[:, :2] + BOXES[:, 2:])
    grasps = np.zeros((n, 1, 5))
    grasps[:, 0, :2] = centres
    grasps[:, 0, 2:4] = GRASP_W, GRASP_H
    probs = np.zeros((n, n, 3))
    probs[..., NONE] = 1.0
    probs[0, 1] = probs[1, 0] = 0.0
    probs[0, 1, PARENT] = 1.0         # [i, j, PARENT]: j lies on i
    probs[1, 0, CHILD] = 1.0
    g = grasps.copy()
    g[..., :4] *= scale
    return Detections(boxes=BOXES * scale, classes=np.array([BAR, DISC, RING]),
                      scores=np.array([0.9, 0.8, 0.7]), grasps=g,
                      grasp_scores=np.ones((n, 1)), relation_probs=probs,
                      class_names=SYNTHETIC_CLASSES, image_size=(int(320 * scale),) * 2)


def _plan(det, target):
    tree = tree_from_detections(det)
    step = next_object(tree, target)
    order = grasp_order(tree, target)
    grasp = chosen_grasp(det, step.index)
    picture = draw_plan(np.full(det.image_size + (3,), 128, np.uint8), det, tree, order,
                        resolve_target(tree, target), grasp, target_name=target,
                        reason=step.reason)
    return picture, order


def _is(picture, xy, colour) -> bool:
    x, y = xy
    return tuple(int(v) for v in picture[int(y), int(x)]) == tuple(colour)


def _badge_centre(box):
    r = BADGE_RADIUS + 2
    return box[2] - r, box[1] + r


def test_the_plan_marks_the_target_the_next_object_its_grasp_and_the_order():
    det = _detections()
    plan, order = _plan(det, "bar")
    assert order == [1, 0]                       # the disc on the bar first
    evaluation = draw_prediction(np.full((320, 320, 3), 128, np.uint8), det, SYNTHETIC_CLASSES,
                                 0.5)
    # the target's frame: the middle of its line lies TARGET_PAD + TARGET_THICKNESS // 2 pixels
    # outside the bar's box (its left, top and right sides)
    x1, y1, x2, y2 = BOXES[0]
    p = TARGET_PAD + TARGET_THICKNESS // 2
    frame = [(x2 - 10, y1 - p), (x1 - p, 0.5 * (y1 + y2)), (x2 + p, y1 + 20)]  # not the label
    for xy in frame:
        assert _is(plan, xy, TARGET_COLOUR), xy
        assert not _is(evaluation, xy, TARGET_COLOUR), xy
    # no frame around the ring (not the target)
    rx1, ry1, rx2, ry2 = BOXES[2]
    assert not _is(plan, (0.5 * (rx1 + rx2), ry1 - p), TARGET_COLOUR)
    assert not _is(plan, (0.5 * (rx1 + rx2), ry1 - NEXT_PAD - 1), NEXT_COLOUR)
    # the object to take now: the disc's frame in NEXT_COLOUR just outside its box (below its
    # bottom side and right of its right side, clear of the bar); its own box is kept
    dx1, dy1, dx2, dy2 = BOXES[1]
    q = NEXT_PAD + NEXT_THICKNESS // 2
    for xy in ((0.5 * (dx1 + dx2) + 20, dy2 + q), (dx2 + q, 0.5 * (dy1 + dy2) + 20)):
        assert _is(plan, xy, NEXT_COLOUR), xy
        assert _is(evaluation, xy, (128, 128, 128)), xy
    assert _is(plan, (0.5 * (dx1 + dx2) + 20, dy2), object_colour(1))
    # its grasp: the opening edges (y = cy -+ h/2) in NEXT_COLOUR at a quarter of their length
    cx, cy = 0.5 * (dx1 + dx2), 0.5 * (dy1 + dy2)
    for y in (cy - GRASP_H / 2, cy + GRASP_H / 2):
        assert _is(plan, (cx - GRASP_W / 4, y), NEXT_COLOUR), y
        assert not _is(evaluation, (cx - GRASP_W / 4, y), NEXT_COLOUR), y
    # the ring's grasp, drawn in the evaluation picture, is not part of the plan
    gx, gy = 0.5 * (rx1 + rx2) - GRASP_W / 4, 0.5 * (ry1 + ry2) - GRASP_H / 2
    assert not _is(evaluation, (gx, gy), (128, 128, 128))      # a thin anti-aliased line
    assert _is(plan, (gx, gy), (128, 128, 128))
    # the order: disc 1 (NEXT_COLOUR), bar 2 (ORDER_COLOUR), measured left of the digit
    for i, colour in ((1, NEXT_COLOUR), (0, ORDER_COLOUR)):
        bx, by = _badge_centre(BOXES[i])
        assert _is(plan, (bx - BADGE_RADIUS + 2, by), colour), i
        assert not _is(evaluation, (bx - BADGE_RADIUS + 2, by), colour), i
    bx, by = _badge_centre(BOXES[2])             # the ring is not in the order
    assert _is(plan, (bx - BADGE_RADIUS + 2, by), (128, 128, 128))


def test_without_a_target_the_order_clears_the_scene_and_nothing_is_framed():
    det = _detections()
    plan, order = _plan(det, None)
    assert sorted(order) == [0, 1, 2] and order.index(1) < order.index(0)
    assert not np.all(plan == np.array(TARGET_COLOUR, np.uint8), axis=-1).any()
    for k, i in enumerate(order):
        bx, by = _badge_centre(BOXES[i])
        assert _is(plan, (bx - BADGE_RADIUS + 2, by), NEXT_COLOUR if k == 0 else ORDER_COLOUR)


@pytest.mark.parametrize("target", ["bar", "star"])
def test_a_small_image_is_enlarged_with_its_marks(target):
    """A 160 x 160 image is drawn at 320 x 320: the marks land at twice the coordinates; a
    target that is not detected (star) frames nothing and the plan clears the scene."""
    det = _detections(scale=0.5)
    plan, order = _plan(det, target)
    assert plan.shape[0] == 320
    x1, y1, x2, y2 = BOXES[0]
    framed = _is(plan, (x1 - TARGET_PAD - TARGET_THICKNESS // 2, 0.5 * (y1 + y2)), TARGET_COLOUR)
    assert framed == (target == "bar")
    bx, by = _badge_centre(BOXES[1])
    assert _is(plan, (bx - BADGE_RADIUS + 2, by), NEXT_COLOUR)


def test_no_detections_draws_the_image_and_says_so():
    det = _detections().subset(np.zeros(3, bool))
    tree = tree_from_detections(det)
    image = np.full((320, 320, 3), 128, np.uint8)
    plan = draw_plan(image, det, tree, [], None, None)
    np.testing.assert_array_equal(plan[:, :320], image)
