"""Tiny VMRD-layout trees for the evaluation tests (docs/data.md layout).

``write_scene_tree(root, scenes, splits)`` writes one 120 x 100 grey JPEG, one annotation and
one grasp file per image: ``scenes[id]`` is a list of objects ``(name, node, box, fathers,
children)`` with ``box`` 0-based (written 1-based) and ``fathers`` / ``children`` the node ids
written in the object's own ``<father>`` / ``<children>`` lists (so a relation can be written
on one side only); each object gets the grasp of :func:`grasp_corners`. ``splits`` maps a
split name to its list of ids (written one per line, repeats kept).
"""

from pathlib import Path

import cv2
import numpy as np


def grasp_corners(box):
    """An axis-aligned 16 x 8 grasp at the box centre, corners p1..p4 (0-based pixels)."""
    cx, cy = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
    return [cx - 8, cy - 4, cx + 8, cy - 4, cx + 8, cy + 4, cx - 8, cy + 4]


def write_scene_tree(root: Path, scenes: dict, splits: dict) -> Path:
    root = Path(root)
    for sub in ("Annotations", "JPEGImages", "Grasps", "ImageSets/Main"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for image_id, objs in scenes.items():
        cv2.imwrite(str(root / "JPEGImages" / f"{image_id}.jpg"),
                    np.full((100, 120, 3), 128, np.uint8))
        xml = [f"<annotation><filename>{image_id}.jpg</filename>",
               "<size><width>120</width><height>100</height><depth>3</depth></size>"]
        lines = []
        for name, node, box, fathers, children in objs:
            x1, y1, x2, y2 = (int(v) + 1 for v in box)  # 1-based in the XML
            xml.append(
                f"<object><name>{name}</name><pose>Unspecified</pose><truncated>0</truncated>"
                f"<difficult>0</difficult><bndbox><xmin>{x1}</xmin><ymin>{y1}</ymin>"
                f"<xmax>{x2}</xmax><ymax>{y2}</ymax></bndbox><index>{node}</index>"
                f"<father>{''.join(f'<num>{f}</num>' for f in fathers)}</father>"
                f"<children>{''.join(f'<num>{c}</num>' for c in children)}</children></object>")
            lines.append(" ".join(f"{v:g}" for v in grasp_corners(box)) + f" {node} {name}")
        xml.append("</annotation>")
        (root / "Annotations" / f"{image_id}.xml").write_text("\n".join(xml))
        (root / "Grasps" / f"{image_id}.txt").write_text("\n".join(lines) + "\n")
    for split, ids in splits.items():
        (root / "ImageSets/Main" / f"{split}.txt").write_text("".join(f"{i}\n" for i in ids))
    return root
