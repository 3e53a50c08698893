"""The picture of a grasp plan (``demo.py``'s ``*_plan.png``): the target, the object to take now
with its grasp, and the order, beside the relationship tree and the plan in words.

Coordinates: pixels of the image given (x right, y down), boxes x1y1x2y2, grasps
``(cx, cy, w, h, theta_deg)`` (docs/conventions.md). NumPy + OpenCV only (no JAX); the drawing
helpers are ``viz.py``'s.

What the scene shows (each mark is in a colour of its own, never one of ``viz``'s object
colours, so that the plan stands out of the detections; the frames lie under the boxes and
labels):

* every detection's box and label (``viz.draw_scene``: its slot colour, ``i:name score``) and
  the "lies on" arrows of the relationship tree the plan was made on;
* **the target**: a ``TARGET_COLOUR`` frame ``TARGET_THICKNESS`` pixels wide, from
  ``TARGET_PAD`` pixels outside its box (``frame_rect``), labelled ``target`` under it;
* **the object to take now** (``order[0]``): a ``NEXT_COLOUR`` frame hugging its box (from
  ``NEXT_PAD`` pixels outside, ``NEXT_THICKNESS`` wide) and the grasp chosen for it
  (``chosen_grasp``) drawn thick (``NEXT_COLOUR`` opening edges, ``viz.JAW_COLOUR`` jaws); no
  other grasp is drawn;
* **the order**: a numbered disc at the top-right corner inside each box of the order (1: now,
  in ``NEXT_COLOUR``; the later picks in ``ORDER_COLOUR``); objects the plan does not take have
  none.

Images whose short side is below ``MIN_SIDE`` pixels are enlarged to it first (the marks keep
their pixel sizes), so that the labels stay readable.
"""

from __future__ import annotations

import cv2
import numpy as np

from mtgrasp_jax.labels import CHILD, NONE
from mtgrasp_jax.viz import JAW_COLOUR, draw_relation_graph, draw_scene

TARGET_COLOUR = (255, 0, 255)
NEXT_COLOUR = (0, 255, 0)
ORDER_COLOUR = (255, 255, 255)
TARGET_PAD = 5            # the target frame lies this many pixels outside the box,
TARGET_THICKNESS = 3      # this many pixels wide
NEXT_PAD = 1              # the frame of the object to take now: 1-3 pixels outside its box
NEXT_THICKNESS = 3
BADGE_RADIUS = 9
MIN_SIDE = 320
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_LINE_H = 16


def _pt(x, y):
    return int(round(float(x))), int(round(float(y)))


def chosen_grasp(det, i: int, top_n: int = 3) -> np.ndarray | None:
    """(5,) the grasp of detection ``i`` that the robot takes (``runtime.select_grasps``: of its
    ``top_n`` best candidates the one closest to the box centre, as ``plan_robot_grasp``
    chooses), or None when it has no valid candidate."""
    from mtgrasp_jax.runtime.grasp_selection import select_grasps

    sl = slice(int(i), int(i) + 1)
    index, grasp = select_grasps(det.grasps[sl], det.grasp_scores[sl], det.boxes[sl],
                                 top_n=top_n, valid=det.grasp_valid[sl])
    return grasp[0] if index[0] >= 0 else None


def tree_relations(tree) -> np.ndarray:
    """(N, N) int relation ids (``labels``) of ``tree``'s accepted edges: ``[i, j] = CHILD``
    when ``i`` lies on ``j`` (``tree.parents[i]`` holds ``j``), NONE elsewhere."""
    n = tree.num_objects
    rel = np.full((n, n), NONE, np.int64)
    for i in range(n):
        for j in tree.parents[i]:
            rel[i, j] = CHILD
    return rel


def badge_centre(box, shape) -> tuple[int, int]:
    """The centre of a box's order disc: ``BADGE_RADIUS + 2`` pixels in from its top-right
    corner, kept inside the picture of ``shape`` ``(H, W, ...)``."""
    r = BADGE_RADIUS + 2
    x = min(max(float(box[2]) - r, r), shape[1] - r)
    y = min(max(float(box[1]) + r, r), shape[0] - r)
    return _pt(x, y)


def frame_rect(box, pad: int, thickness: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """The corners of a frame drawn around ``box`` (x1y1x2y2): its line's centre lies
    ``pad + thickness // 2`` pixels outside the box, so it covers the pixels ``pad`` to
    ``pad + thickness - 1`` outside each side."""
    d = pad + thickness // 2
    return _pt(box[0] - d, box[1] - d), _pt(box[2] + d, box[3] + d)


def _frame(img, box, pad: int, thickness: int, colour) -> None:
    a, b = frame_rect(box, pad, thickness)
    cv2.rectangle(img, a, b, colour, thickness)


def _badge(img, box, number: int, colour) -> None:
    c = badge_centre(box, img.shape)
    cv2.circle(img, c, BADGE_RADIUS + 1, (0, 0, 0), -1, cv2.LINE_AA)
    cv2.circle(img, c, BADGE_RADIUS, colour, -1, cv2.LINE_AA)
    text = str(number)
    scale = 0.45 if number < 10 else 0.35
    (tw, th), _ = cv2.getTextSize(text, _FONT, scale, 1)
    cv2.putText(img, text, (c[0] - tw // 2, c[1] + th // 2), _FONT, scale, (0, 0, 0), 1,
                cv2.LINE_AA)


def _thick_grasp(img, grasp) -> None:
    from mtgrasp_jax.geometry.grasps import rect_to_corners

    p1, p2, p3, p4 = (_pt(*p) for p in rect_to_corners(np.asarray(grasp, np.float64)))
    for a, b, colour in ((p1, p2, NEXT_COLOUR), (p3, p4, NEXT_COLOUR), (p2, p3, JAW_COLOUR),
                         (p4, p1, JAW_COLOUR)):
        cv2.line(img, a, b, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.line(img, a, b, colour, 2, cv2.LINE_AA)


def _wrap(text: str, width_px: int, scale: float) -> list[str]:
    words, lines, line = text.split(), [], ""
    for w in words:
        trial = f"{line} {w}".strip()
        if line and cv2.getTextSize(trial, _FONT, scale, 1)[0][0] > width_px:
            lines.append(line)
            line = w
        else:
            line = trial
    return lines + ([line] if line else [])


def plan_lines(tree, order, target_index, target_name, reason) -> list[str]:
    """The plan in words, one panel line each (before wrapping)."""
    if tree.num_objects == 0:
        return ["nothing detected: no plan"]
    if target_index is not None:
        head = f"target: [{target_index}] {tree.name(target_index)}"
    elif target_name:
        head = f"target: {target_name} (not detected)"
    else:
        head = "no target: clear the scene"
    lines = [head]
    for k, i in enumerate(order, 1):
        tag = " (now)" if k == 1 else ""
        tag += " (target)" if i == target_index else ""
        lines.append(f"{k}. [{i}] {tree.name(i)}{tag}")
    if reason:
        lines.append(f"now: {reason}")
    return lines


def draw_plan(image, det, tree, order, target_index=None, grasp=None, *, target_name=None,
              reason: str = "") -> np.ndarray:
    """The plan picture (module docstring): the scene with the plan's marks | the tree and the
    plan in words.

    Args:
      image: (H, W, 3) uint8 RGB, the image the detections refer to.
      det: ``runtime.Detections`` of the objects planned over (the indices of ``tree`` and
        ``order``).
      tree: the ``runtime.RelationTree`` of ``det``.
      order: the grasp order (detection indices, ``runtime.grasp_order``); ``order[0]`` is the
        object to take now. Empty: no marks.
      target_index: the target's detection index, or None (no target, or not detected).
      grasp: (5,) the grasp chosen for ``order[0]`` (image pixels), or None / NaN: none drawn.
      target_name: the target class asked for (shown when it was not detected).
      reason: why ``order[0]`` is taken now (``runtime.next_object``'s reason).
    Returns:
      (H', W', 3) uint8 RGB: the scene enlarged by ``f = max(1, MIN_SIDE / min(H, W))``, a gap
      and the panel (``viz.hstack``).
    """
    from mtgrasp_jax.viz import hstack

    img = np.clip(np.asarray(image), 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    f = max(1.0, MIN_SIDE / min(h, w))
    boxes = np.asarray(det.boxes, np.float64).reshape(-1, 4)
    if f > 1.0:
        img = cv2.resize(img, (int(round(w * f)), int(round(h * f))),
                         interpolation=cv2.INTER_LINEAR)
        boxes = boxes * f
    names = det.class_names
    rel = tree_relations(tree)
    order = [int(i) for i in order]
    # The frames go under the detections' boxes and labels (viz.draw_scene), which stay legible.
    frames = np.ascontiguousarray(img).copy()
    if target_index is not None:
        _frame(frames, boxes[target_index], TARGET_PAD, TARGET_THICKNESS, TARGET_COLOUR)
    if order:
        _frame(frames, boxes[order[0]], NEXT_PAD, NEXT_THICKNESS, NEXT_COLOUR)
    scene = draw_scene(frames, boxes, det.classes, names, relations=rel, scores=det.scores)
    if target_index is not None:
        x1, _, _, y2 = boxes[target_index]
        (tw, th), _ = cv2.getTextSize("target", _FONT, 0.45, 1)
        ty = min(int(y2 + TARGET_PAD + TARGET_THICKNESS + th + 4), scene.shape[0] - 4)
        tx = int(min(max(x1 - TARGET_PAD, 0), scene.shape[1] - tw - 4))
        cv2.rectangle(scene, (tx, ty - th - 3), (tx + tw + 3, ty + 3), TARGET_COLOUR, -1)
        cv2.putText(scene, "target", (tx + 1, ty), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    if order:
        if grasp is not None and np.all(np.isfinite(np.asarray(grasp, np.float64))):
            g = np.asarray(grasp, np.float64).copy()
            g[:4] *= f
            _thick_grasp(scene, g)
        for k, i in enumerate(order, 1):
            _badge(scene, boxes[i], k, NEXT_COLOUR if k == 1 else ORDER_COLOUR)
    sh = scene.shape[0]
    pw = max(240, int(sh * 0.8))
    text = []
    for line in plan_lines(tree, order, target_index, target_name, reason):
        text += _wrap(line, pw - 12, 0.45)
    graph_h = max(sh - _LINE_H * len(text) - 12, 160)
    graph = draw_relation_graph(rel, det.classes, names, size=(graph_h, pw), scores=det.scores)
    words = np.full((_LINE_H * len(text) + 12, pw, 3), 255, np.uint8)
    for k, line in enumerate(text):
        cv2.putText(words, line, (6, 16 + _LINE_H * k), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return hstack([scene, np.concatenate([graph, words], axis=0)])
