"""The VMRD reader (docs/data.md) and its command line (``check``, ``show``).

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
  the other is derived (PARENT <-> CHILD); two sides that contradict are a problem.
* Grasp lines ``x1 y1 x2 y2 x3 y3 x4 y4 node_id [ignored tokens]`` (no -1 shift), converted
  with ``geometry.grasps.corners_to_rect``; the owner is the object with that node id.
  Blank lines are ignored.
* The image size comes from the JPEG header (no decoding; OpenCV decodes as a fallback for
  files whose header cannot be parsed). A file whose header is fine but whose body is corrupt
  is only found when the image is loaded (``SceneRecord.load_image`` raises).

Problems (each a ``VMRDFormatError``, a ``ValueError``, naming the file and, for grasps, the
line): missing file, id listed in ImageSets without files, unreadable image, malformed XML or
numbers, missing or duplicate ``<index>``, unknown class, zero-area box, image without objects,
relation naming a missing node (or the object itself), contradicting relation sides, grasp line
with too few tokens, grasp naming a missing node, degenerate (zero-size) grasp. With
``strict=True`` the first problem raises; with ``strict=False`` an image with problems is
skipped with one warning line (``logging``), its problems are appended to ``problems`` and
``skipped`` is incremented.
"""

from __future__ import annotations

import argparse
import logging
import sys
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import numpy as np

from mtgrasp_jax.data.jpeg import image_size
from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.data.synthetic import is_synthetic_root
from mtgrasp_jax.geometry.grasps import corners_to_rect
from mtgrasp_jax.labels import (
    CHILD,
    CLASS_LIST_TITLES,
    CLASS_LISTS,
    NONE,
    PARENT,
    VMRD_CLASSES,
    class_list_by_name,
    mirror_relation,
)

log = logging.getLogger(__name__)


class VMRDFormatError(ValueError):
    """A problem in a VMRD-layout dataset; the message starts with ``file[:line]: ``."""


def _num(text, what, where, problems, cast=float):
    try:
        v = cast(text.strip())
    except (AttributeError, ValueError):
        problems.append(f"{where}: malformed number {text!r} for {what}")
        return None
    if isinstance(v, float) and not np.isfinite(v):
        problems.append(f"{where}: non-finite number {text!r} for {what}")
        return None
    return v


def _int_token(tok):
    v = float(tok)
    if not np.isfinite(v) or v != int(v):
        raise ValueError(tok)
    return int(v)


class VMRDReader:
    """Reads a VMRD-layout dataset into ``SceneRecord``s (module docstring for the rules).

    Args:
      root: the dataset directory.
      classes: class names indexed by class id (``labels.VMRD_CLASSES``, or e.g.
        ``labels.SYNTHETIC_CLASSES``).
      strict: raise ``VMRDFormatError`` at the first problem (True), or skip bad images and
        record their problems (False).
      warn: with ``strict=False``, log one warning line per skipped image.
    Attributes:
      problems: list of str ``file[:line]: what`` (grows with every read).
      skipped: number of images skipped (strict=False only).
      names_seen: ``Counter`` of every ``<name>`` read (lower-cased, stripped), known or not.
    """

    def __init__(self, root, classes=VMRD_CLASSES, strict=True, warn=True):
        self.root = Path(root)
        self.classes = tuple(classes)
        self.class_index = {c.lower().strip(): i for i, c in enumerate(self.classes) if i > 0}
        self.strict = strict
        self.warn = warn
        self.problems: list[str] = []
        self.skipped = 0
        self.names_seen: Counter[str] = Counter()

    # -- splits ---------------------------------------------------------------------------------

    def split_ids(self, split) -> list[str]:
        """The ids in ``ImageSets/Main/<split>.txt`` (blank lines ignored)."""
        path = self.root / "ImageSets" / "Main" / f"{split}.txt"
        if not path.is_file():
            raise VMRDFormatError(f"{path}: missing file (split {split!r})")
        return [ln.split()[0] for ln in path.read_text().splitlines() if ln.strip()]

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
        hw = image_size(jpg_path)
        if hw is None:
            problems.append(f"{jpg_path}: unreadable image")
        objects = self._parse_xml(xml_path, problems)
        if objects is None:
            return None
        n = len(objects)
        node_ids = np.array([o["index"] for o in objects], np.int32)
        node_to_obj = {int(v): i for i, v in enumerate(node_ids)}
        relations = self._relations(xml_path, objects, node_to_obj, problems)
        grasps, owner = self._parse_grasps(grasp_path, node_to_obj, problems)
        if problems or hw is None:
            return None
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
        return rel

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
            if rect[2] <= 1e-6 or rect[3] <= 1e-6:
                problems.append(f"{where}: degenerate grasp rectangle (w={rect[2]:.3g}, "
                                f"h={rect[3]:.3g})")
                continue
            grasps.append(rect)
            owner.append(j)
        return (np.array(grasps, np.float32).reshape(-1, 5), np.array(owner, np.int32))


_REL = {PARENT: "parent", CHILD: "child", NONE: "none"}


# ----------------------------------------------------------------------------------------------
# Command line.


def default_class_list(root) -> str:
    """The class list to check ``root`` with: ``"synthetic"`` when it holds the built-in scenes
    (their generator's manifest, ``synthetic.read_manifest``), else ``"vmrd"``."""
    return "synthetic" if is_synthetic_root(root) else "vmrd"


def wrong_class_list(where, names, classes) -> str | None:
    """One line when ``classes`` is the wrong list for ``where`` (a root, or an image): some of
    the class ``names`` read there are not in ``classes`` and every one is in another of
    ``labels.CLASS_LISTS``; else None."""
    names = {n for n in names if n}
    known = {c.lower().strip() for c in classes[1:]}
    if not names or names <= known:
        return None
    for other in CLASS_LISTS:
        other_known = {c.lower().strip() for c in class_list_by_name(other)[1:]}
        if other_known != known and names <= other_known:
            return (f"every class in {where} is a {CLASS_LIST_TITLES[other]} class: "
                    f"use --classes {other}")
    return None


def _hist(counter, keys=None):
    keys = sorted(counter) if keys is None else keys
    return ", ".join(f"{k}: {counter[k]}" for k in keys)


def check(root, classes=VMRD_CLASSES, out=None) -> int:
    """Print a summary of every split and every problem; returns the number of problems.

    When ``classes`` is the wrong list for ``root`` (:func:`wrong_class_list`) the problems are
    counted but not listed: one line says which list to use instead.
    """
    out = sys.stdout if out is None else out
    reader = VMRDReader(root, classes=classes, strict=False, warn=False)
    splits = reader.splits()
    if not splits:
        reader.problems.append(f"{Path(root) / 'ImageSets' / 'Main'}: missing split files")
    per_obj, per_cls = Counter(), Counter()
    for split in splits:
        before = reader.skipped
        try:
            recs = reader.read_split(split)
        except VMRDFormatError as e:
            reader.problems.append(str(e))
            continue
        n_obj = sum(r.num_objects for r in recs)
        n_g = sum(len(r.grasps) for r in recs)
        n_rel = sum(int((r.relations == PARENT).sum()) for r in recs)
        print(f"split {split}: {len(recs)} images ({reader.skipped - before} skipped), "
              f"{n_obj} objects, {n_g} grasps, {n_rel} parent-child pairs", file=out)
        for r in recs:
            per_obj[r.num_objects] += 1
            per_cls.update(int(c) for c in r.classes)
    print(f"objects per image: {_hist(per_obj)}", file=out)
    print("classes: " + ", ".join(f"{classes[c]}: {per_cls[c]}" for c in sorted(per_cls)),
          file=out)
    hint = wrong_class_list(root, reader.names_seen, classes)
    if hint is not None:
        print(f"problems: {len(reader.problems)} (not listed: the class list does not fit)",
              file=out)
        print(hint, file=out)
        return len(reader.problems)
    print(f"problems: {len(reader.problems)}", file=out)
    for p in reader.problems:
        print(p, file=out)
    return len(reader.problems)


def show(root, image_id, out_path, classes=VMRD_CLASSES, split=None, augment_seed=None):
    """Draw one image's ground truth (``viz.draw_scene`` + the relationship tree) to a file."""
    from mtgrasp_jax import viz

    reader = VMRDReader(root, classes=classes, strict=True)
    if split is not None and image_id not in reader.split_ids(split):
        raise VMRDFormatError(f"{reader.root / 'ImageSets' / 'Main' / split}.txt: id "
                              f"{image_id!r} not in split {split!r}")
    try:
        rec = reader.read_record(image_id)
    except VMRDFormatError as e:
        hint = wrong_class_list(f"image {image_id}", reader.names_seen, classes)
        if hint is not None:
            raise VMRDFormatError(f"{e}; {hint}") from None
        raise
    image, boxes, grasps = rec.load_image(), rec.boxes, rec.grasps
    if augment_seed is not None:
        from mtgrasp_jax.data.augment import random_augment

        rng = np.random.default_rng(augment_seed)
        image, boxes, grasps = random_augment(image, boxes, grasps, rng)
    f = 320.0 / min(image.shape[:2])
    if f > 1:  # small pictures are enlarged so that the labels stay readable
        import cv2

        image = cv2.resize(np.asarray(image, np.float32), None, fx=f, fy=f,
                           interpolation=cv2.INTER_LINEAR)
        boxes = boxes * f
        grasps = grasps.copy()
        grasps[:, :4] *= f
    scene = viz.draw_scene(image, boxes, rec.classes, classes, grasps, rec.grasp_owner,
                           rec.relations)
    graph = viz.draw_relation_graph(rec.relations, rec.classes, classes,
                                    size=(image.shape[0], max(240, image.shape[1] // 2)))
    viz.save_image(out_path, viz.hstack([scene, graph]))


CLASSES_HELP = ("the class list (labels.py): default synthetic where ROOT holds the built-in "
                "synthetic scenes (their manifest.json), else vmrd")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mtgrasp_jax.data.vmrd", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    pc = sub.add_parser("check", help="summarise a dataset and list its problems")
    pc.add_argument("root")
    pc.add_argument("--classes", choices=CLASS_LISTS, default=None, help=CLASSES_HELP)
    ps = sub.add_parser("show", help="draw one image's ground truth")
    ps.add_argument("root")
    ps.add_argument("--id", required=True)
    ps.add_argument("--split", default=None)
    ps.add_argument("--augment", type=int, default=None, metavar="SEED",
                    help="apply the random training augmentation with this seed")
    ps.add_argument("--classes", choices=CLASS_LISTS, default=None, help=CLASSES_HELP)
    ps.add_argument("--out", required=True)
    a = p.parse_args(argv)
    classes = class_list_by_name(a.classes or default_class_list(a.root))
    if a.cmd == "check":
        return 1 if check(a.root, classes) else 0
    try:
        show(a.root, a.id, a.out, classes, a.split, a.augment)
    except VMRDFormatError as e:
        print(e, file=sys.stderr)
        return 1
    print(a.out)
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    sys.exit(main())
