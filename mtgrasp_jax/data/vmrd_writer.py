"""The VMRD writer: one image's files in the layout ``data/vmrd.py`` reads (docs/data.md).

The built-in synthetic scenes (``data/synthetic.py``) and the simulator's scenes
(``sim/dataset.py``) are written by this module, so both read back through the same reader with
the same conventions:

```
<root>/JPEGImages/<id>.jpg          the RGB image, JPEG quality ``JPEG_QUALITY``
<root>/Annotations/<id>.xml         VOC: <name>, <bndbox> (1-based), <index>, <father>, <children>
<root>/Grasps/<id>.txt              x1 y1 x2 y2 x3 y3 x4 y4 node_id class_name (one decimal)
<root>/ImageSets/Main/<split>.txt   image ids, one per line
```

Conventions (what the reader gives back, ``data/vmrd.py``):

* **Boxes** are 0-based continuous ``(x1, y1, x2, y2)`` (``geometry/boxes.py``). The XML holds
  whole pixel indices, 1-based: ``xmin = floor(x1) + 1``, ``xmax = ceil(x2) + 1`` (and so for
  y). The reader subtracts 1, so a box with whole-pixel corners (the synthetic scenes') comes
  back exactly, and any other box comes back as the smallest whole-pixel box that contains it:
  never empty, never cut. (For whole and non-negative corners this is ``int(x) + 1``.)
* **Grasps** are ``(cx, cy, w, h, theta)`` rectangles (``geometry/grasps.py``), written as
  their four corners (``rect_to_corners``) with one decimal, then the owner's node id and
  class name; the reader turns the corners back into the rectangle (``corners_to_rect``), so a
  grasp comes back to within the rounding of its corners (0.05 px).
* **Relations**: ``relations[i, j]`` is the ``labels`` id of the ordered pair (object i,
  object j): ``CHILD`` (i lies on j) lists j in i's ``<father>``, ``PARENT`` (j lies on i)
  lists j in i's ``<children>``; both sides are written, in the order of the objects'
  indices. The reader mirrors the matrix back.
* **Node ids** (``<index>``) are the caller's; ``order`` is the order the objects appear in the
  XML and the grasp file (a permutation of the object indices), so the reader's node-id
  handling, not the file order, decides which object is which.

Anything else a generator writes (the synthetic scenes' ``Masks/``, the simulator's ``Depth/``,
each one's ``manifest.json``) is its own.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from mtgrasp_jax.geometry.grasps import rect_to_corners
from mtgrasp_jax.labels import CHILD, PARENT

JPEG_QUALITY = 92
LAYOUT = ("Annotations", "JPEGImages", "Grasps", "ImageSets/Main")


@dataclasses.dataclass(frozen=True)
class SceneAnnotation:
    """One image's labels, in the writer's terms (module docstring for the conventions).

    Attributes:
      names: N class names (written as they are; the reader lower-cases and strips them).
      boxes: (N, 4) 0-based continuous ``x1y1x2y2``, ``x2 > x1`` and ``y2 > y1``.
      node_ids: N distinct ints, each object's ``<index>``.
      relations: (N, N) ``labels`` ids, ``relations[i, j]`` the label of (object i, object j).
      grasps: N arrays (G_k, 5) of ``(cx, cy, w, h, theta)``, object k's grasps.
      order: the objects' order in the files, a permutation of ``range(N)`` (None: index
        order).
    """

    names: Sequence[str]
    boxes: np.ndarray
    node_ids: Sequence[int]
    relations: np.ndarray
    grasps: Sequence[np.ndarray]
    order: Sequence[int] | None = None

    def file_order(self) -> list[int]:
        n = len(self.names)
        order = list(range(n)) if self.order is None else [int(i) for i in self.order]
        if sorted(order) != list(range(n)):
            raise ValueError(f"order {order} is not a permutation of the {n} objects")
        return order


def bndbox(box) -> tuple[int, int, int, int]:
    """The XML's 1-based ``(xmin, ymin, xmax, ymax)`` of a 0-based continuous box (module
    docstring); ``ValueError`` for a box the reader would refuse (empty or not finite)."""
    x1, y1, x2, y2 = (float(v) for v in box)
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)) or x2 <= x1 or y2 <= y1:
        raise ValueError(f"box {(x1, y1, x2, y2)} is empty or not finite")
    return (math.floor(x1) + 1, math.floor(y1) + 1, math.ceil(x2) + 1, math.ceil(y2) + 1)


def annotation_xml(image_id: str, size, scene: SceneAnnotation, folder: str) -> str:
    """The VOC-style XML of one image: ``size`` ``(H, W)``, ``folder`` its ``<folder>``."""
    h, w = size
    rel = np.asarray(scene.relations)
    node_ids = [int(v) for v in scene.node_ids]
    n = len(scene.names)
    lines = ["<annotation>", f"  <folder>{folder}</folder>",
             f"  <filename>{image_id}.jpg</filename>",
             f"  <size><width>{w}</width><height>{h}</height><depth>3</depth></size>"]
    for i in scene.file_order():
        xmin, ymin, xmax, ymax = bndbox(scene.boxes[i])
        fathers = [node_ids[j] for j in range(n) if rel[i, j] == CHILD]
        children = [node_ids[j] for j in range(n) if rel[i, j] == PARENT]
        lines += [
            "  <object>",
            f"    <name>{scene.names[i]}</name>",
            "    <pose>Unspecified</pose>",
            "    <truncated>0</truncated>",
            "    <difficult>0</difficult>",
            "    <bndbox>"
            f"<xmin>{xmin}</xmin><ymin>{ymin}</ymin>"
            f"<xmax>{xmax}</xmax><ymax>{ymax}</ymax></bndbox>",
            f"    <index>{node_ids[i]}</index>",
            "    <father>" + "".join(f"<num>{v}</num>" for v in fathers) + "</father>",
            "    <children>" + "".join(f"<num>{v}</num>" for v in children) + "</children>",
            "  </object>",
        ]
    lines.append("</annotation>")
    return "\n".join(lines) + "\n"


def grasp_text(scene: SceneAnnotation) -> str:
    """The grasp file of one image: a line per grasp, objects in file order."""
    lines = []
    for i in scene.file_order():
        for g in scene.grasps[i]:
            c = rect_to_corners(np.asarray(g)).reshape(-1)
            lines.append(" ".join(f"{v:.1f}" for v in c) + f" {int(scene.node_ids[i])} "
                         f"{scene.names[i]}")
    return "\n".join(lines) + "\n"


def make_layout(root, extra: Sequence[str] = ()) -> None:
    """Create the layout's folders under ``root`` (and the generator's ``extra`` ones)."""
    for sub in (*LAYOUT, *extra):
        (Path(root) / sub).mkdir(parents=True, exist_ok=True)


def write_scene(root, image_id: str, image, scene: SceneAnnotation, folder: str) -> None:
    """Write one image's JPEG, XML and grasp file under ``root`` (``make_layout`` first).

    ``image``: (H, W, 3) uint8 RGB. ``OSError`` when the image cannot be written,
    ``ValueError`` for a box the reader would refuse.
    """
    root = Path(root)
    image = np.asarray(image)
    xml = annotation_xml(image_id, image.shape[:2], scene, folder)
    path = root / "JPEGImages" / f"{image_id}.jpg"
    if not cv2.imwrite(str(path), image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
        raise OSError(f"could not write {path}")
    (root / "Annotations" / f"{image_id}.xml").write_text(xml)
    (root / "Grasps" / f"{image_id}.txt").write_text(grasp_text(scene))


def write_split(root, split: str, ids: Sequence[str]) -> None:
    """``ImageSets/Main/<split>.txt``: the ids, one per line."""
    (Path(root) / "ImageSets" / "Main" / f"{split}.txt").write_text("".join(f"{i}\n"
                                                                            for i in ids))
