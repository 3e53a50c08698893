"""Pictures of scenes: boxes, class names, grasp rectangles, relations, the relationship tree.

All functions take and return ``uint8`` RGB images ``(H, W, 3)``; coordinates are pixels of the
image given (x right, y down; boxes x1y1x2y2, grasps ``(cx, cy, w, h, theta)`` as in
docs/conventions.md). NumPy + OpenCV only (no JAX).

Drawing conventions:

* each object gets its own colour (box, label, its grasps' opening edges);
* grasp rectangles: the opening edges p1 -> p2 and p3 -> p4 are thin lines in the object's
  colour, the jaw edges p2 -> p3 and p4 -> p1 thick lines in ``JAW_COLOUR``;
* relation arrows point **from the object on top to the object it lies on** (from the child to
  the parent: the arrow reads "lies on"), drawn between box centres;
* the relationship tree panel (:func:`draw_relation_graph`) puts the objects that can be
  grasped now (nothing on top) in the top row and every object one row below the lowest of the
  objects lying on it, with the same "lies on" arrows.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from mtgrasp_jax.atomic import write_bytes_atomic
from mtgrasp_jax.geometry.grasps import rect_to_corners
from mtgrasp_jax.labels import CHILD, PARENT

JAW_COLOUR = (255, 40, 40)
ARROW_COLOUR = (255, 255, 255)

_PALETTE = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (23, 190, 207),
    (227, 119, 194), (188, 189, 34), (140, 86, 75), (0, 128, 255), (255, 220, 0),
    (0, 200, 140), (160, 160, 255),
], dtype=np.uint8)


def object_colour(i: int) -> tuple[int, int, int]:
    """The RGB colour of object slot ``i``."""
    c = _PALETTE[int(i) % len(_PALETTE)]
    return int(c[0]), int(c[1]), int(c[2])


def _label(img, text, x, y, colour, scale=0.45):
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x = int(np.clip(x, 0, max(img.shape[1] - tw - 2, 0)))
    y = int(np.clip(y, th + 2, img.shape[0] - 2))
    cv2.rectangle(img, (x, y - th - 2), (x + tw + 2, y + base - 1), colour, -1)
    lum = 0.299 * colour[0] + 0.587 * colour[1] + 0.114 * colour[2]
    ink = (0, 0, 0) if lum > 140 else (255, 255, 255)
    cv2.putText(img, text, (x + 1, y - 1), cv2.FONT_HERSHEY_SIMPLEX, scale, ink, 1, cv2.LINE_AA)


def _pt(p):
    return int(round(float(p[0]))), int(round(float(p[1])))


def draw_grasp(img, grasp, colour, thickness=1):
    """Draw one grasp ``(cx, cy, w, h, theta)`` in place: opening edges in ``colour``, jaws red."""
    c = rect_to_corners(np.asarray(grasp, np.float64))
    p1, p2, p3, p4 = c
    cv2.line(img, _pt(p1), _pt(p2), colour, thickness, cv2.LINE_AA)
    cv2.line(img, _pt(p3), _pt(p4), colour, thickness, cv2.LINE_AA)
    cv2.line(img, _pt(p2), _pt(p3), JAW_COLOUR, thickness + 1, cv2.LINE_AA)
    cv2.line(img, _pt(p4), _pt(p1), JAW_COLOUR, thickness + 1, cv2.LINE_AA)


def draw_scene(image, boxes, classes, class_names, grasps=None, grasp_owner=None,
               relations=None, scores=None) -> np.ndarray:
    """Draw a scene's objects, grasps and relations on a copy of ``image``.

    Args:
      image: (H, W, 3) uint8 RGB (a float image in [0, 255] is accepted and clipped).
      boxes: (N, 4) x1y1x2y2 pixels. classes: (N,) int class ids. class_names: sequence
        indexed by class id.
      grasps: optional (G, 5) ``(cx, cy, w, h, theta)``; grasp_owner: optional (G,) object index
        for each grasp (colour); without it grasps are drawn in white.
      relations: optional (N, N) relation ids (``labels``); ``relations[i, j] == CHILD`` (i lies
        on j) or ``relations[j, i] == PARENT`` draws an arrow from i to j.
      scores: optional (N,) detection scores shown after the class name.
    Returns:
      (H, W, 3) uint8 RGB.
    """
    img = np.ascontiguousarray(np.clip(np.asarray(image), 0, 255).astype(np.uint8)).copy()
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    classes = np.asarray(classes).reshape(-1)
    n = len(boxes)
    if grasps is not None:
        grasps = np.asarray(grasps, np.float64).reshape(-1, 5)
        owner = None if grasp_owner is None else np.asarray(grasp_owner).reshape(-1)
        for g in range(len(grasps)):
            colour = object_colour(owner[g]) if owner is not None else (255, 255, 255)
            draw_grasp(img, grasps[g], colour)
    for i in range(n):
        x1, y1, x2, y2 = boxes[i]
        cv2.rectangle(img, _pt((x1, y1)), _pt((x2, y2)), object_colour(i), 2)
    if relations is not None:
        rel = np.asarray(relations)
        centres = 0.5 * (boxes[:, :2] + boxes[:, 2:])
        for i in range(n):
            for j in range(n):
                if i != j and (rel[i, j] == CHILD or (rel[j, i] == PARENT and rel[i, j] != PARENT)):
                    a, b = centres[i], centres[j]
                    cv2.arrowedLine(img, _pt(a), _pt(b), (0, 0, 0), 4, cv2.LINE_AA,
                                    tipLength=0.12)
                    cv2.arrowedLine(img, _pt(a), _pt(b), ARROW_COLOUR, 2, cv2.LINE_AA,
                                    tipLength=0.12)
    for i in range(n):
        c = int(classes[i])
        name = class_names[c] if 0 <= c < len(class_names) else str(c)
        text = f"{i}:{name}" + (f" {float(scores[i]):.2f}" if scores is not None else "")
        _label(img, text, boxes[i, 0], boxes[i, 1] - 2, object_colour(i))
    return img


def relation_levels(relations) -> np.ndarray:
    """(N,) int row of each object in the tree: 0 if nothing lies on it, else 1 + the largest
    row of the objects lying on it (cycles are cut after N rounds)."""
    rel = np.asarray(relations)
    n = rel.shape[0]
    on_top = (rel == PARENT) | (rel.T == CHILD)  # on_top[i, j]: j lies on i
    np.fill_diagonal(on_top, False)
    level = np.zeros(n, np.int64)
    for _ in range(n):
        new = np.array([1 + level[on_top[i]].max() if on_top[i].any() else 0 for i in range(n)],
                       dtype=np.int64)
        new = np.minimum(new, n - 1)
        if np.array_equal(new, level):
            break
        level = new
    return level


def draw_relation_graph(relations, classes, class_names, size=(240, 320),
                        scores=None) -> np.ndarray:
    """The manipulation relationship tree as a small picture.

    Args:
      relations: (N, N) relation ids (``labels``). classes: (N,) int class ids. class_names:
        indexed by class id. size: ``(H, W)`` of the panel. scores: optional (N,).
    Returns:
      (H, W, 3) uint8 RGB: one labelled node per object, in the colour of its slot (the same as
      :func:`draw_scene`), rows by :func:`relation_levels` (top row: graspable now), arrows
      from each object to the object it lies on.
    """
    h, w = size
    img = np.full((h, w, 3), 245, np.uint8)
    rel = np.asarray(relations)
    classes = np.asarray(classes).reshape(-1)
    n = len(classes)
    if n == 0:
        return img
    level = relation_levels(rel)
    rows = int(level.max()) + 1
    pos = np.zeros((n, 2))
    for r in range(rows):
        idx = np.nonzero(level == r)[0]
        for k, i in enumerate(idx):
            pos[i] = ((k + 0.5) * w / len(idx), (r + 0.5) * h / rows)
    for i in range(n):
        for j in range(n):
            if i != j and (rel[i, j] == CHILD or (rel[j, i] == PARENT and rel[i, j] != PARENT)):
                a, b = pos[i], pos[j]
                d = (b - a) / max(np.linalg.norm(b - a), 1e-6)
                cv2.arrowedLine(img, _pt(a + 14 * d), _pt(b - 14 * d), (60, 60, 60), 2,
                                cv2.LINE_AA, tipLength=0.15)
    for i in range(n):
        c = int(classes[i])
        name = class_names[c] if 0 <= c < len(class_names) else str(c)
        text = f"{i}:{name}" + (f" {float(scores[i]):.2f}" if scores is not None else "")
        cv2.circle(img, _pt(pos[i]), 12, object_colour(i), -1, cv2.LINE_AA)
        (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        cv2.putText(img, text, (int(pos[i][0] - tw / 2), int(pos[i][1] + 26)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "arrow: lies on; top row: graspable now", (4, h - 6),
                cv2.FONT_HERSHEY_SIMPLEX, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
    return img


def hstack(images, gap=4) -> np.ndarray:
    """Place uint8 RGB images side by side (top-aligned, white gaps)."""
    hmax = max(im.shape[0] for im in images)
    parts = []
    for k, im in enumerate(images):
        pad = np.full((hmax, im.shape[1], 3), 255, np.uint8)
        pad[:im.shape[0]] = im
        parts.append(pad)
        if k + 1 < len(images):
            parts.append(np.full((hmax, gap, 3), 255, np.uint8))
    return np.concatenate(parts, axis=1)


def save_image(path, image) -> None:
    """Write a uint8 RGB image (PNG/JPEG by extension; PNG without one) atomically
    (``mtgrasp_jax.atomic``: the old file or the whole new one, never a partial one)."""
    ext = os.path.splitext(os.fspath(path))[1] or ".png"
    ok, data = cv2.imencode(ext, np.ascontiguousarray(np.asarray(image)[:, :, ::-1]))
    if not ok:
        raise OSError(f"{path}: could not encode the image as {ext}")
    write_bytes_atomic(path, data.tobytes())
