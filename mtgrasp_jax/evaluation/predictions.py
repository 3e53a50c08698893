"""The per-image prediction structure the metrics consume, and its JSON form.

``ImagePrediction`` holds one image's detections in ORIGINAL image pixels (the same frame as
``SceneRecord``; coordinates, grasps and relation labels as in docs/conventions.md):

* ``boxes``: (D, 4) float64 x1y1x2y2, 0-based continuous (``geometry/boxes.py``);
* ``classes``: (D,) int64 class ids 1..C (0, background, is rejected);
* ``scores``: (D,) float64;
* ``grasps``: (D, 5) float64, the top-1 grasp of each detection as ``(cx, cy, w, h, theta)``
  (``geometry/grasps.py``); a row of NaN means "no grasp" and is never a correct grasp;
* ``relations``: a ``pair_labels.PairLabels`` over the detections, in ``labels`` ids:
  ``relations[i, j]`` is the label of the ordered pair (detection i, detection j), PARENT = i is
  the parent of j (j lies on i, j must be removed first), CHILD, NONE. Mirrored
  (``relations[j, i]`` is the mirror of ``relations[i, j]``), diagonal NONE, NONE wherever
  nothing was predicted; stored per labelled pair, so its memory does not grow as D^2
  (``np.asarray`` gives the dense (D, D) matrix). Pass a dense mirrored matrix or a
  ``PairLabels``; build it from a list of ``(i, j, rel)`` with :meth:`ImagePrediction.from_pairs`.

The evaluation takes the one label per unordered pair as given; how the network's two
directions are combined into it is the inference code's decision.

JSON file (``load_predictions`` / ``predictions_to_json``)::

    {"IMAGE_ID": {"detections": [{"box": [x1, y1, x2, y2], "class": "NAME", "score": S,
                                  "grasp": [x1, y1, x2, y2, x3, y3, x4, y4]}, ...],
                  "relations": [[i, j, "parent" | "child" | "none"], ...]}, ...}

* boxes and grasp corners in 0-based original-image pixels; the grasp corners are in VMRD order
  p1..p4 (``geometry/grasps.corners_to_rect``); ``"grasp"`` may be missing or ``null`` (no grasp);
* ``[i, j, "parent"]``: detection i is the parent of detection j (j lies on i) -> PARENT at
  (i, j) and CHILD at (j, i). A pair given in neither direction is "none"; a pair given in
  both directions (or twice) must agree, else it is an error; ``i == j`` is an error;
* an image-level object may hold only the keys ``detections`` and ``relations`` (both optional,
  default empty) so that a misspelt key cannot silently drop every relation; extra keys inside a
  detection (e.g. a grasp score) are ignored;
* at most ``MAX_DETECTIONS_PER_IMAGE`` (1000) detections per image are read: a file with more
  is an error (keep each image's highest-scoring detections), so that neither memory nor the
  per-pair work of the relationship metrics can grow without bound;
* every problem raises ``PredictionFormatError`` naming the file, the image and the field, e.g.
  ``predictions.json: image 000123, detections[2].grasp: expected 8 numbers, got 6``; so do a
  file that is not JSON, an integer too long for Python to read (over 4300 digits), nesting
  too deep for the JSON reader, and a number too large for a float.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from mtgrasp_jax.atomic import write_json_atomic
from mtgrasp_jax.evaluation.pair_labels import PairLabels
from mtgrasp_jax.geometry.grasps import corners_to_rect, rect_to_corners
from mtgrasp_jax.labels import BACKGROUND, RELATION_NAMES

MAX_DETECTIONS_PER_IMAGE = 1000  # what the JSON reader accepts per image (module docstring)


class PredictionFormatError(ValueError):
    """Malformed prediction input; the message names the source, the image and the field."""


@dataclasses.dataclass(frozen=True)
class ImagePrediction:
    """One image's detections (see the module docstring for every field's convention)."""

    boxes: np.ndarray
    classes: np.ndarray
    scores: np.ndarray
    grasps: np.ndarray
    relations: PairLabels  # a dense mirrored (D, D) matrix is accepted and converted

    def __post_init__(self):
        boxes = np.asarray(self.boxes, np.float64).reshape(-1, 4)
        d = boxes.shape[0]
        classes = np.asarray(self.classes, np.int64).reshape(-1)
        scores = np.asarray(self.scores, np.float64).reshape(-1)
        grasps = np.asarray(self.grasps, np.float64).reshape(-1, 5)
        for name, arr in (("classes", classes), ("scores", scores), ("grasps", grasps)):
            if arr.shape[0] != d:
                raise ValueError(f"ImagePrediction: {name} has {arr.shape[0]} rows, boxes {d}")
        if not (np.all(np.isfinite(boxes)) and np.all(np.isfinite(scores))):
            raise ValueError("ImagePrediction: boxes and scores must be finite")
        relations = self.relations
        if not isinstance(relations, PairLabels):
            dense = np.asarray(relations, np.int64)
            if dense.size == 0:
                dense = dense.reshape(0, 0)
            if dense.shape != (d, d):
                raise ValueError(f"ImagePrediction: relations shape {dense.shape}, want {(d, d)}")
            try:
                relations = PairLabels.from_dense(dense)
            except ValueError as e:
                raise ValueError(f"ImagePrediction: {e}") from None
        elif relations.num != d:
            raise ValueError(f"ImagePrediction: relations of {relations.num} detections, "
                             f"boxes {d}")
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "classes", classes)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "grasps", grasps)
        object.__setattr__(self, "relations", relations)

    @property
    def num_detections(self) -> int:
        return int(self.boxes.shape[0])

    @classmethod
    def empty(cls) -> ImagePrediction:
        return cls(np.zeros((0, 4)), np.zeros((0,), np.int64), np.zeros((0,)),
                   np.zeros((0, 5)), np.zeros((0, 0), np.int64))

    @classmethod
    def from_pairs(cls, boxes, classes, scores, grasps,
                   pairs: Iterable[tuple[int, int, int]] = ()) -> ImagePrediction:
        """Build from a list of ``(i, j, rel)`` (rel a ``labels`` id for the ordered pair (i, j)).

        Missing pairs are NONE; the mirror is filled in. Raises ``ValueError`` for an index out
        of range, ``i == j`` or two disagreeing labels for one unordered pair.
        """
        d = np.asarray(boxes).reshape(-1, 4).shape[0]
        return cls(boxes, classes, scores, grasps, PairLabels.from_triples(d, pairs))


# ----------------------------------------------------------------------------------------------
# JSON


def _short(value) -> str:
    """``repr`` of a JSON value for a message, at most about 40 characters."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10 ** 30:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _numbers(value, n: int, where: str) -> list[float]:
    if not isinstance(value, list | tuple):
        raise PredictionFormatError(f"{where}: expected a list of {n} numbers, got "
                                    f"{type(value).__name__}")
    if len(value) != n:
        raise PredictionFormatError(f"{where}: expected {n} numbers, got {len(value)}")
    out = []
    for k, v in enumerate(value):
        try:
            f = float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan
        except OverflowError:  # an int beyond the float range
            f = math.nan
        if not math.isfinite(f):
            raise PredictionFormatError(f"{where}[{k}]: expected a finite number, got "
                                        f"{_short(v)}")
        out.append(f)
    return out


def _parse_image(entry, class_index: Mapping[str, int], where: str) -> ImagePrediction:
    if not isinstance(entry, dict):
        raise PredictionFormatError(f"{where}: expected an object with 'detections' and "
                                    f"'relations', got {type(entry).__name__}")
    unknown = sorted(set(entry) - {"detections", "relations"})
    if unknown:
        raise PredictionFormatError(f"{where}: unknown key {unknown[0]!r} (expected "
                                    "'detections' and 'relations')")
    dets = entry.get("detections", [])
    if not isinstance(dets, list):
        raise PredictionFormatError(f"{where}, detections: expected a list, got "
                                    f"{type(dets).__name__}")
    if len(dets) > MAX_DETECTIONS_PER_IMAGE:
        raise PredictionFormatError(
            f"{where}, detections: {len(dets)} detections, more than the "
            f"{MAX_DETECTIONS_PER_IMAGE} per image that are read (keep the highest-scoring ones)")
    boxes, classes, scores, grasps = [], [], [], []
    for k, det in enumerate(dets):
        w = f"{where}, detections[{k}]"
        if not isinstance(det, dict):
            raise PredictionFormatError(f"{w}: expected an object, got {type(det).__name__}")
        for key in ("box", "class", "score"):
            if key not in det:
                raise PredictionFormatError(f"{w}: missing '{key}'")
        box = _numbers(det["box"], 4, f"{w}.box")
        if box[2] < box[0] or box[3] < box[1]:
            raise PredictionFormatError(f"{w}.box: x2 < x1 or y2 < y1 in {box}")
        name = det["class"]
        if not isinstance(name, str) or name.strip().lower() not in class_index:
            raise PredictionFormatError(f"{w}.class: unknown class {_short(name)}")
        score = _numbers([det["score"]], 1, f"{w}.score")[0]
        grasp = det.get("grasp")
        if grasp is None:
            rect = [math.nan] * 5
        else:
            corners = np.asarray(_numbers(grasp, 8, f"{w}.grasp"), np.float64)
            rect = corners_to_rect(corners).tolist()
        boxes.append(box)
        classes.append(class_index[name.strip().lower()])
        scores.append(score)
        grasps.append(rect)
    rels = entry.get("relations", [])
    if not isinstance(rels, list):
        raise PredictionFormatError(f"{where}, relations: expected a list, got "
                                    f"{type(rels).__name__}")
    triples = []
    for k, item in enumerate(rels):
        w = f"{where}, relations[{k}]"
        if not isinstance(item, list | tuple) or len(item) != 3:
            raise PredictionFormatError(f"{w}: expected [i, j, \"parent\"|\"child\"|\"none\"]")
        i, j, r = item
        for name, v in (("i", i), ("j", j)):
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < len(dets):
                raise PredictionFormatError(
                    f"{w}: {name} = {_short(v)} is not a detection index (0..{len(dets) - 1})")
        if not isinstance(r, str) or r.strip().lower() not in RELATION_NAMES:
            raise PredictionFormatError(f"{w}: relation {_short(r)} is not one of "
                                        f"{RELATION_NAMES}")
        triples.append((i, j, RELATION_NAMES.index(r.strip().lower())))
    try:
        relations = PairLabels.from_triples(len(dets), triples)
    except ValueError as e:
        raise PredictionFormatError(f"{where}, {e}") from None
    return ImagePrediction(
        np.asarray(boxes, np.float64).reshape(-1, 4), np.asarray(classes, np.int64),
        np.asarray(scores, np.float64), np.asarray(grasps, np.float64).reshape(-1, 5),
        relations)


def parse_predictions(obj, class_names: Sequence[str], source: str = "predictions",
                      image_ids: Iterable[str] | None = None) -> dict[str, ImagePrediction]:
    """Validate and convert a decoded JSON object into ``{image_id: ImagePrediction}``.

    Args:
      obj: the decoded JSON (module docstring). class_names: the class list, index 0
        background (its name is not accepted as a detection class). source: named in errors.
      image_ids: if given, the split's ids: an id in ``obj`` that is not among them is an
        error (a prediction file for another split must not be scored silently). Ids of the
        split missing from ``obj`` are simply images without detections (the caller fills
        them in).
    Raises:
      PredictionFormatError on any problem.
    """
    if not isinstance(obj, dict):
        raise PredictionFormatError(f"{source}: expected a JSON object keyed by image id, got "
                                    f"{type(obj).__name__}")
    class_index = {n.strip().lower(): k for k, n in enumerate(class_names) if n != BACKGROUND}
    allowed = None if image_ids is None else set(image_ids)
    out = {}
    for image_id, entry in obj.items():
        if allowed is not None and image_id not in allowed:
            raise PredictionFormatError(
                f"{source}: image {image_id} is not in the evaluated split")
        out[image_id] = _parse_image(entry, class_index, f"{source}: image {image_id}")
    return out


def load_predictions(path: str | os.PathLike, class_names: Sequence[str],
                     image_ids: Iterable[str] | None = None) -> dict[str, ImagePrediction]:
    """Read a prediction JSON file (``parse_predictions``); errors name the file's base name."""
    source = os.path.basename(os.fspath(path))
    try:
        with open(path, encoding="utf-8") as f:
            obj = json.load(f)
    except OSError as e:
        raise PredictionFormatError(f"{source}: cannot read: {e.strerror or e}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PredictionFormatError(f"{source}: not valid JSON: {e}") from None
    except RecursionError:
        raise PredictionFormatError(f"{source}: cannot be read: its JSON is nested too deeply "
                                    "(arrays or objects inside one another)") from None
    except ValueError:  # an integer literal beyond sys.get_int_max_str_digits() digits
        raise PredictionFormatError(f"{source}: cannot be read: an integer in it has more than "
                                    f"{sys.get_int_max_str_digits()} digits") from None
    return parse_predictions(obj, class_names, source, image_ids)


def predictions_to_json(predictions: Mapping[str, ImagePrediction],
                        class_names: Sequence[str]) -> dict:
    """The JSON form (module docstring) of ``{image_id: ImagePrediction}``.

    Each unordered pair with a non-NONE label is written once, as ``[i, j, name]`` with i < j.
    A NaN grasp is written as ``null``.
    """
    out = {}
    for image_id, p in predictions.items():
        dets = []
        for k in range(p.num_detections):
            g = p.grasps[k]
            grasp = None if np.any(~np.isfinite(g)) else rect_to_corners(g).reshape(8).tolist()
            dets.append({"box": p.boxes[k].tolist(), "class": class_names[int(p.classes[k])],
                         "score": float(p.scores[k]), "grasp": grasp})
        ii, jj, lab = p.relations.pairs()
        rels = [[int(i), int(j), RELATION_NAMES[int(r)]]
                for i, j, r in zip(ii, jj, lab, strict=True)]
        out[str(image_id)] = {"detections": dets, "relations": rels}
    return out


def save_predictions(path: str | os.PathLike, predictions: Mapping[str, ImagePrediction],
                     class_names: Sequence[str]) -> None:
    """Write ``predictions_to_json`` to ``path`` atomically (``mtgrasp_jax.atomic``)."""
    write_json_atomic(path, predictions_to_json(predictions, class_names))
