"""The VMRD reader (docs/data.md); its command line (``check``, ``show``) is ``vmrd_check.py``.

Layout read::

    <root>/Annotations/<id>.xml        VOC-style, one per image
    <root>/JPEGImages/<id>.jpg
    <root>/Grasps/<id>.txt             one grasp rectangle per line
    <root>/ImageSets/Main/<split>.txt  image ids, one per line

Rules (docs/data.md; boxes and grasps: docs/conventions.md):

* ``<name>``: lower-cased and stripped, looked up in ``classes`` (index = class id).
* ``<bndbox>``: 1-based; 1 is subtracted from every coordinate (``geometry/boxes.py``).
* ``<index>``: the object's node id; grasps and relations refer to it, not to the file order.
* ``<father>`` / ``<children>``: zero or more ``<num>`` node ids. The label of the ordered
  pair (o1, o2) is PARENT if index(o2) is in children(o1), else CHILD if index(o2) is in
  father(o1), else NONE. The matrix is then mirrored: where only one side of a pair is given,
  the other is derived (PARENT <-> CHILD); two sides that contradict are a problem. With
  ``relation_labels="one_sided"`` (``data.relation_labels``; the authors' loader) the labels
  are the ones given, unmirrored: the side that does not list the pair reads NONE (the
  problems found are the same either way: contradictions and cycles are read mirrored).
* Grasp lines ``x1 y1 x2 y2 x3 y3 x4 y4 node_id [ignored tokens]`` (no -1 shift), converted
  with ``geometry.grasps.corners_to_rect``; the owner is the object with that node id.
  Blank lines are ignored.
* The image size comes from the JPEG header (``data/jpeg.py``; OpenCV decodes as a fallback
  for files that are not JPEGs). Every JPEG's structure is walked to its end-of-image marker
  (a truncated file is a problem) without decoding; ``decode_images=True`` (``vmrd check``) also
  decodes each image completely and verifies it. ``SceneRecord.load_image`` raises for a file
  that does not decode.
* Split files: UTF-8, one id per line (its first token), blank lines ignored.

Problems (each a ``VMRDFormatError``, a ``ValueError``, naming the file and, for grasps and
split files, the line): missing file, id listed in ImageSets without files, a split line that is
not UTF-8, an id listed twice in a split, unreadable, truncated or corrupt image, an impossible
image size (``jpeg.MAX_SIDE``), malformed XML or numbers, a number that does not fit the dtype it
is stored in (float32 coordinates, int32 node ids), missing or duplicate ``<index>``, unknown
class, zero-area box, image without objects, relation naming a missing node (or the object
itself), contradicting relation sides, a cycle of "lies on" relations, grasp line with too few
tokens, grasp naming a missing node, degenerate (zero-size) grasp. With ``strict=True`` the
first problem raises; with ``strict=False`` an image (or a split line) with problems is skipped
with one warning line (``logging``), its problems are appended to ``problems`` and ``skipped``
is incremented (split lines are not images: they are not counted in ``skipped``).

Relations listed by one object only (A lists B as father or child, B does not list A the other
way) are not problems: the other side is derived; ``one_sided`` counts them per XML file.
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import numpy as np

from mtgrasp_jax.data.jpeg import image_problem
from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.data.synthetic import is_synthetic_root, read_manifest
from mtgrasp_jax.geometry.grasps import corners_to_rect
from mtgrasp_jax.labels import CHILD, CLASS_LISTS, NONE, PARENT, VMRD_CLASSES, mirror_relation

log = logging.getLogger(__name__)


RELATION_LABELS = ("mirrored", "one_sided")


class VMRDFormatError(ValueError):
    """A problem in a VMRD-layout dataset; the message starts with ``file[:line]: ``."""


FLOAT32_MAX = float(np.finfo(np.float32).max)
INT32_RANGE = (-2**31, 2**31 - 1)


def _num(text, what, where, problems, cast=float):
    try:
        v = cast(text.strip())
    except (AttributeError, ValueError):
        problems.append(f"{where}: malformed number {text!r} for {what}")
        return None
    if isinstance(v, float) and not np.isfinite(v):
        problems.append(f"{where}: non-finite number {text!r} for {what}")
        return None
    if isinstance(v, float) and abs(v) > FLOAT32_MAX:
        problems.append(f"{where}: {text.strip()!r} for {what} does not fit float32, the dtype "
                        "coordinates are stored in")
        return None
    if isinstance(v, int) and not INT32_RANGE[0] <= v <= INT32_RANGE[1]:
        problems.append(f"{where}: {text.strip()!r} for {what} does not fit int32, the dtype "
                        "node ids are stored in")
        return None
    return v


def _int_token(tok):
    try:
        return int(tok)
    except ValueError:
        pass
    v = float(tok)
    if not np.isfinite(v) or v != int(v):
        raise ValueError(tok)
    return int(v)


def _find_cycle(lies_on: np.ndarray) -> list[int] | None:
    """One cycle ``[i, j, ..., i]`` of the directed graph ``lies_on`` ((n, n) bool, an edge
    i -> j where object i lies on object j), or None."""
    n = len(lies_on)
    state = [0] * n     # 0 unvisited, 1 on the stack, 2 done
    stack: list[int] = []

    def visit(u):
        state[u] = 1
        stack.append(u)
        for v in np.flatnonzero(lies_on[u]):
            v = int(v)
            if state[v] == 1:
                return stack[stack.index(v):] + [v]
            if state[v] == 0 and (cycle := visit(v)):
                return cycle
        stack.pop()
        state[u] = 2
        return None

    for u in range(n):
        if state[u] == 0 and (cycle := visit(u)):
            return cycle
    return None


class VMRDReader:
    """Reads a VMRD-layout dataset into ``SceneRecord``s (module docstring for the rules).

    Args:
      root: the dataset directory.
      classes: class names indexed by class id (``labels.VMRD_CLASSES``, or e.g.
        ``labels.SYNTHETIC_CLASSES``).
      strict: raise ``VMRDFormatError`` at the first problem (True), or skip bad images and
        record their problems (False).
      warn: with ``strict=False``, log one warning line per skipped image (or split line).
      decode_images: decode every image completely and verify it (``jpeg.image_problem``);
        slower. Without it each JPEG's structure is still walked to its end.
      relation_labels: ``"mirrored"`` (a pair listed on one side only gets the mirrored label
        on the other) or ``"one_sided"`` (it reads NONE there); module docstring.
    Attributes:
      problems: list of str ``file[:line]: what`` (grows with every read).
      skipped: number of images skipped (strict=False only).
      names_seen: ``Counter`` of every ``<name>`` read (lower-cased, stripped), known or not.
      one_sided: ``{xml path: number of object pairs whose relation only one side lists}``.
    """

    def __init__(self, root, classes=VMRD_CLASSES, strict=True, warn=True, decode_images=False,
                 relation_labels="mirrored"):
        if relation_labels not in RELATION_LABELS:
            raise ValueError(f"relation_labels: expected one of {RELATION_LABELS}, got "
                             f"{relation_labels!r}")
        self.relation_labels = relation_labels
        self.root = Path(root)
        self.classes = tuple(classes)
        self.class_index = {c.lower().strip(): i for i, c in enumerate(self.classes) if i > 0}
        self.strict = strict
        self.warn = warn
        self.decode_images = decode_images
        self.problems: list[str] = []
        self.skipped = 0
        self.names_seen: Counter[str] = Counter()
        self.one_sided: dict[str, int] = {}

    # -- splits ---------------------------------------------------------------------------------

    def split_path(self, split) -> Path:
        return self.root / "ImageSets" / "Main" / f"{split}.txt"

    def split_ids(self, split) -> list[str]:
        """The ids in ``ImageSets/Main/<split>.txt``, in file order (blank lines ignored). A line
        that is not UTF-8 and a repeated id are problems (not strict: the line is skipped)."""
        path = self.split_path(split)
        if not path.is_file():
            raise VMRDFormatError(f"{path}: missing file (split {split!r})")
        try:
            data = path.read_bytes()
        except OSError as e:
            raise VMRDFormatError(f"{path}: unreadable ({e.strerror})") from None
        data = data.removeprefix(b"\xef\xbb\xbf")      # a UTF-8 byte-order mark
        ids: list[str] = []
        first_line: dict[str, int] = {}
        for ln, raw in enumerate(data.splitlines(), 1):
            try:
                toks = raw.decode("utf-8").split()
            except UnicodeDecodeError as e:
                self._split_problem(f"{path}:{ln}: not UTF-8 (byte 0x{raw[e.start]:02x} at "
                                    f"column {e.start + 1})")
                continue
            if not toks:
                continue
            image_id = toks[0]
            if image_id in first_line:
                self._split_problem(f"{path}:{ln}: id {image_id!r} listed twice (first on line "
                                    f"{first_line[image_id]})")
                continue
            first_line[image_id] = ln
            ids.append(image_id)
        return ids

    def _split_problem(self, problem):
        if self.strict:
            raise VMRDFormatError(problem)
        self.problems.append(problem)
        if self.warn:
            log.warning("skipping a split line: %s", problem)

    def splits(self) -> list[str]:
        """Names of the splits under ``ImageSets/Main`` (sorted)."""
        d = self.root / "ImageSets" / "Main"
        return sorted(p.stem for p in d.glob("*.txt")) if d.is_dir() else []

    def read_split(self, split) -> list[SceneRecord]:
        """All records of a split, in file order (bad images skipped when not strict)."""
        out = []
        for image_id in self.split_ids(split):
            rec = self.read_record(image_id)
            if rec is not None:
                out.append(rec)
        return out

    # -- one image ------------------------------------------------------------------------------

    def read_record(self, image_id) -> SceneRecord | None:
        """One image's record; None (and a warning) if it has problems and ``strict`` is False."""
        problems: list[str] = []
        rec = self._parse(str(image_id), problems)
        if problems:
            if self.strict:
                raise VMRDFormatError(problems[0])
            self.problems.extend(problems)
            self.skipped += 1
            if self.warn:
                log.warning("skipping image %s: %s%s", image_id, problems[0],
                            f" (+{len(problems) - 1} more)" if len(problems) > 1 else "")
            return None
        return rec

    def _parse(self, image_id, problems):
        xml_path = self.root / "Annotations" / f"{image_id}.xml"
        jpg_path = self.root / "JPEGImages" / f"{image_id}.jpg"
        grasp_path = self.root / "Grasps" / f"{image_id}.txt"
        missing = [p for p in (xml_path, jpg_path, grasp_path) if not p.is_file()]
        if len(missing) == 3:
            problems.append(f"{xml_path}: missing file (id {image_id!r} is listed in ImageSets "
                            "but has no annotation, image or grasp file)")
            return None
        for p in missing:
            problems.append(f"{p}: missing file")
        if missing:
            return None
        hw, image_bad = image_problem(jpg_path, decode=self.decode_images)
        if image_bad is not None:
            problems.append(image_bad)
        objects = self._parse_xml(xml_path, problems)
        if objects is None:
            return None
        n = len(objects)
        node_to_obj = {o["index"]: i for i, o in enumerate(objects)}
        relations = self._relations(xml_path, objects, node_to_obj, problems)
        grasps, owner = self._parse_grasps(grasp_path, node_to_obj, problems)
        if problems or hw is None:
            return None
        node_ids = np.array([o["index"] for o in objects], np.int32)  # each fits: _num
        return SceneRecord(
            image_id=image_id,
            image_path=str(jpg_path),
            height=int(hw[0]),
            width=int(hw[1]),
            boxes=np.array([o["box"] for o in objects], np.float32).reshape(n, 4),
            classes=np.array([o["cls"] for o in objects], np.int32),
            node_ids=node_ids,
            grasps=grasps,
            grasp_owner=owner,
            relations=relations,
        )

    def _parse_xml(self, path, problems):
        try:
            tree = ET.parse(path)
        except (ET.ParseError, OSError) as e:
            problems.append(f"{path}: malformed XML ({e})")
            return None
        objects = []
        seen = set()
        for k, obj in enumerate(tree.getroot().iter("object")):
            where = f"{path}: object {k}"
            o = {}
            name_el = obj.find("name")
            name = (name_el.text or "").lower().strip() if name_el is not None else ""
            self.names_seen[name] += 1
            if name not in self.class_index:
                problems.append(f"{where}: unknown class {name!r}")
            o["cls"] = self.class_index.get(name, 0)
            idx_el = obj.find("index")
            if idx_el is None or idx_el.text is None:
                problems.append(f"{where}: missing <index>")
                idx = None
            else:
                idx = _num(idx_el.text, "<index>", where, problems, _int_token)
            if idx is not None and idx in seen:
                problems.append(f"{where}: duplicate node id {idx} in <index>")
            seen.add(idx)
            o["index"] = -1 if idx is None else idx
            bb = obj.find("bndbox")
            box = []
            for tag in ("xmin", "ymin", "xmax", "ymax"):
                el = bb.find(tag) if bb is not None else None
                if el is None or el.text is None:
                    problems.append(f"{where}: missing <bndbox>/<{tag}>")
                    box.append(None)
                else:
                    box.append(_num(el.text, f"<{tag}>", where, problems))
            if None not in box:
                box = [v - 1.0 for v in box]
                if box[2] <= box[0] or box[3] <= box[1]:
                    problems.append(f"{where}: zero-area box (xmin, ymin, xmax, ymax) = "
                                    f"{tuple(v + 1 for v in box)}")
            else:
                box = [0.0] * 4
            o["box"] = box
            for tag in ("father", "children"):
                nums = []
                el = obj.find(tag)
                if el is not None:
                    for num in el.iter("num"):
                        v = _num(num.text or "", f"<{tag}>/<num>", where, problems, _int_token)
                        if v is not None:
                            nums.append(v)
                o[tag] = nums
            objects.append(o)
        if not objects:
            problems.append(f"{path}: image has no objects")
            return None
        return objects

    def _relations(self, path, objects, node_to_obj, problems):
        n = len(objects)
        before = len(problems)
        given = np.full((n, n), NONE, np.int32)
        for i, o in enumerate(objects):
            for tag, label in (("children", PARENT), ("father", CHILD)):
                for v in o[tag]:
                    j = node_to_obj.get(v)
                    if j is None:
                        problems.append(f"{path}: object {i} (node {o['index']}): <{tag}> "
                                        f"names missing node {v}")
                    elif j == i:
                        problems.append(f"{path}: object {i} (node {o['index']}): <{tag}> "
                                        "names the object itself")
                    elif given[i, j] != NONE and given[i, j] != label:
                        problems.append(f"{path}: object {i} (node {o['index']}): node {v} is "
                                        "both in <father> and <children>")
                    elif given[i, j] == NONE:
                        given[i, j] = label
        rel = given.copy()
        for i in range(n):
            for j in range(n):
                if i == j:
                    continue
                back = mirror_relation(given[j, i])
                if given[i, j] == NONE:
                    rel[i, j] = back
                elif given[j, i] != NONE and back != given[i, j] and i < j:
                    problems.append(
                        f"{path}: relation of nodes {objects[i]['index']} and "
                        f"{objects[j]['index']} contradicts: node {objects[i]['index']} says "
                        f"{_REL[given[i, j]]}, node {objects[j]['index']} says "
                        f"{_REL[given[j, i]]}")
        listed = given != NONE
        self.one_sided[str(path)] = int(np.triu(listed != listed.T).sum())
        if len(problems) == before and (cycle := _find_cycle(rel == CHILD)):
            nodes = [objects[k]["index"] for k in cycle]
            problems.append(f"{path}: relation cycle: node {nodes[0]} " + "".join(
                f"lies on node {v}, which " for v in nodes[1:-1])
                + f"lies on node {nodes[-1]} (a stack has no cycle)")
        return given if self.relation_labels == "one_sided" else rel

    def _parse_grasps(self, path, node_to_obj, problems):
        grasps, owner = [], []
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            problems.append(f"{path}: unreadable ({e})")
            return np.zeros((0, 5), np.float32), np.zeros((0,), np.int32)
        for ln, line in enumerate(text.splitlines(), 1):
            toks = line.split()
            if not toks:
                continue
            where = f"{path}:{ln}"
            if len(toks) < 9:
                problems.append(f"{where}: grasp line has {len(toks)} tokens, need 8 corner "
                                "coordinates and a node id")
                continue
            try:
                c = np.array([float(t) for t in toks[:8]], np.float64)
                if not np.all(np.isfinite(c)):
                    raise ValueError
            except ValueError:
                problems.append(f"{where}: malformed number in grasp corners {toks[:8]}")
                continue
            if np.abs(c).max() > FLOAT32_MAX:
                problems.append(f"{where}: grasp corner {toks[int(np.abs(c).argmax())]!r} does "
                                "not fit float32, the dtype grasps are stored in")
                continue
            try:
                node = _int_token(toks[8])
            except ValueError:
                problems.append(f"{where}: malformed grasp node id {toks[8]!r}")
                continue
            j = node_to_obj.get(node)
            if j is None:
                problems.append(f"{where}: grasp names missing node {node}")
                continue
            rect = corners_to_rect(c)
            if not np.all(np.abs(rect) <= FLOAT32_MAX):
                problems.append(f"{where}: grasp rectangle {tuple(float(v) for v in rect[:4])} "
                                "does not fit float32, the dtype grasps are stored in")
                continue
            if rect[2] <= 1e-6 or rect[3] <= 1e-6:
                problems.append(f"{where}: degenerate grasp rectangle (w={rect[2]:.3g}, "
                                f"h={rect[3]:.3g})")
                continue
            grasps.append(rect)
            owner.append(j)
        return (np.array(grasps, np.float32).reshape(-1, 5), np.array(owner, np.int32))


_REL = {PARENT: "parent", CHILD: "child", NONE: "none"}




def default_class_list(root) -> str:
    """The class list to read ``root`` with: ``"synthetic"`` when it holds the built-in scenes
    (their generator's manifest, ``synthetic.read_manifest``), the manifest's ``"class_list"``
    when it names one of ``labels.CLASS_LISTS`` (the simulator's scenes write ``"sim"``), else
    ``"vmrd"``."""
    if is_synthetic_root(root):
        return "synthetic"
    m = read_manifest(root)
    if isinstance(m, dict) and m.get("class_list") in CLASS_LISTS:
        return m["class_list"]
    return "vmrd"


if __name__ == "__main__":   # python -m mtgrasp_jax.data.vmrd check|show: vmrd_check.py
    import runpy

    runpy.run_module("mtgrasp_jax.data.vmrd_check", run_name="__main__", alter_sys=True)
