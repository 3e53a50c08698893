"""The relation ground truth as annotated, one side of each pair only (``--protocol authors``).

``SceneRecord.relations`` is mirrored (docs/data.md): where an annotation gives a pair on one
side only (the child lists its father but the father does not list the child, or the other
way round) the reader derives the other side. The authors' relationship evaluation reads the
label of an ordered pair (o1, o2) from o1's own lists only:

    PARENT if node(o2) is in children(o1), else CHILD if node(o2) is in father(o1), else NONE

so a relation written on one side reads as NONE from the other. :func:`one_sided_relations`
gives that (N, N) matrix; since the record does not keep the lists, it reads them again from
the image's annotation, ``<root>/Annotations/<id>.xml`` beside ``<root>/JPEGImages/`` where the
record's image lies, with the reader's rules (``data/vmrd.py``: objects in document order,
``<index>`` the node id, ``<num>`` integers, possibly written as ``5.0``). The objects read must
be the record's (same number, same node ids), else ``AnnotationMismatch``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.labels import CHILD, NONE, PARENT


class AnnotationMismatch(ValueError):
    """The annotation file cannot be read again, or is not the one the record was read from."""


def annotation_path(record: SceneRecord) -> Path:
    """``<root>/Annotations/<id>.xml`` of a record read from ``<root>/JPEGImages/<id>.jpg``."""
    return Path(record.image_path).parent.parent / "Annotations" / f"{record.image_id}.xml"


def _integer(text, path, what) -> int:
    try:
        v = float((text or "").strip())
        if v != int(v):
            raise ValueError
        return int(v)
    except (ValueError, OverflowError):
        raise AnnotationMismatch(f"{path}: malformed integer {text!r} in {what}") from None


def annotated_lists(path) -> list[tuple[int, list[int], list[int]]]:
    """``(node id, fathers, children)`` of every object of an annotation, in document order."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as e:
        raise AnnotationMismatch(f"{path}: cannot read the annotation again ({e})") from None
    out = []
    for obj in root.iter("object"):
        node = _integer(obj.findtext("index"), path, "<index>")
        lists = []
        for tag in ("father", "children"):
            el = obj.find(tag)
            lists.append([] if el is None else
                         [_integer(n.text, path, f"<{tag}>") for n in el.iter("num")])
        out.append((node, lists[0], lists[1]))
    return out


def one_sided_matrix(node_ids, fathers, children) -> np.ndarray:
    """(N, N) int32: the label of (o1, o2) from o1's own lists (module docstring)."""
    node_ids = [int(v) for v in node_ids]
    n = len(node_ids)
    rel = np.full((n, n), NONE, np.int32)
    for i in range(n):
        kids, dads = set(children[i]), set(fathers[i])
        for j in range(n):
            if j == i:
                continue
            if node_ids[j] in kids:
                rel[i, j] = PARENT
            elif node_ids[j] in dads:
                rel[i, j] = CHILD
    return rel


def one_sided_relations(record: SceneRecord) -> np.ndarray:
    """(N, N) int32 one-sided relation matrix of ``record``, read from its annotation."""
    path = annotation_path(record)
    objs = annotated_lists(path)
    nodes = [o[0] for o in objs]
    if nodes != [int(v) for v in np.asarray(record.node_ids).tolist()]:
        raise AnnotationMismatch(
            f"{path}: its objects (node ids {nodes}) are not those of the record read before "
            f"({np.asarray(record.node_ids).tolist()}); was the file changed?")
    return one_sided_matrix(nodes, [o[1] for o in objs], [o[2] for o in objs])


def read_one_sided(records: Iterable[SceneRecord]) -> dict[str, np.ndarray]:
    """``{image_id: one_sided_relations(record)}`` for every record."""
    return {r.image_id: one_sided_relations(r) for r in records}
