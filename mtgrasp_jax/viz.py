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
from typing import NamedTuple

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
    """Draw one grasp ``(cx, cy, w, h, theta)`` in place: opening edges in ``colour``, jaws red.

    ``ValueError`` unless the grasp is five finite numbers (an object without a grasp has no
    row to draw: ``runtime.select_detection_grasps`` leaves it out)."""
    g = np.asarray(grasp, np.float64).reshape(-1)
    if g.shape != (5,) or not np.all(np.isfinite(g)):
        raise ValueError(f"draw_grasp: a grasp is five finite numbers (cx, cy, w, h, theta), "
                         f"got {g.tolist()} (an object without a grasp has no row to draw)")
    c = rect_to_corners(g)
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
      grasps: optional (G, 5) ``(cx, cy, w, h, theta)``, all finite (``ValueError`` otherwise:
        an object without a grasp has no row); grasp_owner: optional (G,) object index for each
        grasp (colour); without it grasps are drawn in white.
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
        if owner is not None and len(owner) != len(grasps):
            raise ValueError(f"draw_scene: {len(grasps)} grasps but {len(owner)} owners")
        bad = ~np.all(np.isfinite(grasps), axis=1)
        if bad.any():
            raise ValueError(f"draw_scene: grasp rows {np.flatnonzero(bad).tolist()} are not "
                             "finite (an object without a grasp has no row to draw)")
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


GRAPH_FOOTER = 14   # pixels at the bottom of the tree panel kept for its one-line legend
_GRAPH_SCALES = (0.4, 0.34, 0.28)   # label font scales tried, largest first


class GraphLayout(NamedTuple):
    """Where :func:`draw_relation_graph` puts things, in pixels of its panel.

    centres: (N, 2) float node centres (x, y). radius: the nodes' radius. texts: the N labels.
    label_boxes: (N, 4) int x1y1x2y2 of each label's text (ink box). scale: the labels' font
    scale. overlaps: whether some label could not be placed clear of the others and of the
    nodes (only in panels too small for their objects).
    """

    centres: np.ndarray
    radius: int
    texts: tuple
    label_boxes: np.ndarray
    scale: float
    overlaps: bool


def _lies_on(relations) -> list:
    """``[(i, j)]``: object i lies on object j (the arrows i -> j), as :func:`draw_scene`."""
    rel = np.asarray(relations)
    n = rel.shape[0]
    return [(i, j) for i in range(n) for j in range(n)
            if i != j and (rel[i, j] == CHILD or (rel[j, i] == PARENT and rel[i, j] != PARENT))]


def _arrow_ends(a, b, radius):
    """The ends of the arrow from node centre ``a`` to ``b``, outside both nodes."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = (b - a) / max(np.linalg.norm(b - a), 1e-6)
    return a + (radius + 2) * d, b - (radius + 2) * d


def _graph_texts(classes, class_names, scores):
    texts = []
    for i, c in enumerate(np.asarray(classes).reshape(-1)):
        c = int(c)
        name = class_names[c] if 0 <= c < len(class_names) else str(c)
        texts.append(f"{i}:{name}" + (f" {float(scores[i]):.2f}" if scores is not None else ""))
    return tuple(texts)


def _hits(box, boxes) -> bool:
    """Whether x1y1x2y2 ``box`` meets any of ``boxes`` (with a 1-pixel gap required)."""
    for b in boxes:
        if box[0] <= b[2] + 1 and b[0] <= box[2] + 1 and box[1] <= b[3] + 1 and b[1] <= box[3] + 1:
            return True
    return False


def _crosses(box, segments) -> bool:
    """Whether x1y1x2y2 ``box`` meets any ``((xa, ya), (xb, yb))`` segment (sampled every
    pixel)."""
    for a, b in segments:
        k = int(np.ceil(np.hypot(b[0] - a[0], b[1] - a[1]))) + 1
        t = np.linspace(0.0, 1.0, k)[:, None]
        q = (1 - t) * np.asarray(a, float) + t * np.asarray(b, float)
        if np.any((q[:, 0] >= box[0] - 1) & (q[:, 0] <= box[2] + 1)
                  & (q[:, 1] >= box[1] - 1) & (q[:, 1] <= box[3] + 1)):
            return True
    return False


def _place_labels(centres, radius, texts, size, scale, segments):
    """Greedy label placement: per node (top row first, left to right) the first of a fixed
    list of spots (below, above, right, left, two rows below or above; then the same shifted
    sideways by a third of the label) inside the panel and clear of every node, placed label
    and arrow; failing that, the first clear of the nodes and labels (crossing an arrow).
    Returns ((N, 4) boxes, whether every label is clear of the nodes and of the other
    labels)."""
    h, w = size
    bottom = h - GRAPH_FOOTER
    nodes = [(x - radius, y - radius, x + radius, y + radius) for x, y in centres]
    placed: list = []
    boxes = np.zeros((len(texts), 4), np.int64)
    clear = True
    order = sorted(range(len(texts)), key=lambda i: (centres[i][1], centres[i][0]))
    for i in order:
        (tw, th), base = cv2.getTextSize(texts[i], cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        th = th + base
        x, y = centres[i]
        r = radius
        spots = [(x - tw / 2, y + r + 2), (x - tw / 2, y - r - 2 - th),
                 (x + r + 3, y - th / 2), (x - r - 3 - tw, y - th / 2),
                 (x - tw / 2, y + r + 4 + th), (x - tw / 2, y - r - 4 - 2 * th)]
        found = {}
        for dx in (0.0, -tw / 3, tw / 3):
            for sx, sy in spots:
                x1 = int(round(min(max(sx + dx, 0), max(w - 1 - tw, 0))))
                y1 = int(round(sy))
                box = (x1, y1, x1 + tw, y1 + th)
                found.setdefault(2, box)
                if y1 < 0 or box[3] > bottom - 1 or _hits(box, placed) or _hits(box, nodes):
                    continue
                found.setdefault(1, box)
                if not _crosses(box, segments):
                    found[0] = box
                    break
            if 0 in found:
                break
        best = min(found)
        clear &= best < 2
        placed.append(found[best])
        boxes[i] = found[best]
    return boxes, clear


def relation_graph_layout(relations, classes, class_names, size=(240, 320),
                          scores=None) -> GraphLayout:
    """The layout of :func:`draw_relation_graph`'s panel: node rows by
    :func:`relation_levels` (top row: graspable now), nodes spread evenly along their row, and
    labels ``"i:name"`` (with the score when given) placed clear of each other and of the nodes,
    at the largest font scale of ``(0.4, 0.34, 0.28)`` where they all fit.

    Args: as :func:`draw_relation_graph`. Returns: :class:`GraphLayout`.
    """
    h, w = size
    classes = np.asarray(classes).reshape(-1)
    n = len(classes)
    texts = _graph_texts(classes, class_names, scores)
    if n == 0:
        return GraphLayout(np.zeros((0, 2)), 12, texts, np.zeros((0, 4), np.int64),
                           _GRAPH_SCALES[0], False)
    level = relation_levels(np.asarray(relations))
    rows = int(level.max()) + 1
    row_h = (h - GRAPH_FOOTER) / rows
    per_row = max(int((level == r).sum()) for r in range(rows))
    radius = int(max(3, min(12, 0.22 * row_h, 0.3 * w / per_row)))
    pos = np.zeros((n, 2))
    for r in range(rows):
        idx = np.nonzero(level == r)[0]
        for k, i in enumerate(idx):
            pos[i] = ((k + 0.5) * w / len(idx), (r + 0.5) * row_h)
    segments = [tuple(_arrow_ends(pos[i], pos[j], radius)) for i, j in _lies_on(relations)]
    for scale in _GRAPH_SCALES:
        boxes, clear = _place_labels(pos, radius, texts, size, scale, segments)
        if clear:
            break
    return GraphLayout(pos, radius, texts, boxes, scale, not clear)


def draw_relation_graph(relations, classes, class_names, size=(240, 320),
                        scores=None) -> np.ndarray:
    """The manipulation relationship tree as a small picture.

    Args:
      relations: (N, N) relation ids (``labels``). classes: (N,) int class ids. class_names:
        indexed by class id. size: ``(H, W)`` of the panel. scores: optional (N,).
    Returns:
      (H, W, 3) uint8 RGB: one labelled node per object, in the colour of its slot (the same as
      :func:`draw_scene`), rows by :func:`relation_levels` (top row: graspable now), arrows
      from each object to the object it lies on; the labels do not cover each other or the
      nodes (:func:`relation_graph_layout`).
    """
    h, w = size
    img = np.full((h, w, 3), 245, np.uint8)
    rel = np.asarray(relations)
    classes = np.asarray(classes).reshape(-1)
    n = len(classes)
    if n == 0:
        return img
    lay = relation_graph_layout(rel, classes, class_names, size, scores)
    pos, r = lay.centres, lay.radius
    for i, j in _lies_on(rel):
        a, b = _arrow_ends(pos[i], pos[j], r)
        cv2.arrowedLine(img, _pt(a), _pt(b), (60, 60, 60), 2, cv2.LINE_AA, tipLength=0.15)
    for i in range(n):
        cv2.circle(img, _pt(pos[i]), r, object_colour(i), -1, cv2.LINE_AA)
    for i in range(n):
        x1, y1, x2, y2 = (int(v) for v in lay.label_boxes[i])
        _, base = cv2.getTextSize(lay.texts[i], cv2.FONT_HERSHEY_SIMPLEX, lay.scale, 1)
        cv2.putText(img, lay.texts[i], (x1, y2 - base), cv2.FONT_HERSHEY_SIMPLEX, lay.scale,
                    (0, 0, 0), 1, cv2.LINE_AA)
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
