"""Where ``evaluate.py`` writes, so that no evaluation replaces another's results.

* ``--ckpt DIR`` writes a **folder**: ``metrics.json``, ``predictions.json`` and the pictures
  ``<image id>.png``. By default it is ``DIR/eval`` for the default settings and
  ``DIR/eval_<settings>`` otherwise (:func:`checkpoint_folder`: ``_authors`` for
  ``--protocol authors``, ``_<split>`` for a split other than ``test``, ``_step<N>`` for
  ``--step N``, ``_<name of the root>`` for ``--data-root``, ``_rel<t>`` for another
  ``--relation-score-threshold``); ``--out`` names another folder.
* ``--predictions P`` writes a **file**: by default ``<P's stem>_metrics<settings>.json``
  beside P (:func:`metrics_path`, the same suffixes but the step and the root); ``--out``
  names another file.

Each output records, under the metrics' ``"evaluation"`` key, which evaluation wrote it (its
*identity*: the command, the workdir or the prediction file, relative to the output, the step,
the split, the data root, the class list, the protocol and the relation score threshold; and,
for a folder, its pictures). That record is the folder's marker: an output that exists is
replaced (whole, a folder by an atomic swap) only when it records the same identity, so
running the same command again refreshes its own results; another evaluation's output, a file
or folder evaluate.py did not write, a training workdir and a dataset root are refused with one
line before anything is read or run. A folder of ``--ckpt`` that holds a file it did not write
(such as the metrics of its ``predictions.json`` scored by ``--predictions``) is refused too:
move that file away, or name another folder with ``--out``.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from mtgrasp_jax.atomic import cannot_create_in, foreign_entries, output_folder_problem
from mtgrasp_jax.evaluation.protocol import OURS
from mtgrasp_jax.evaluation.relations import RELATION_SCORE_THRESHOLD

CKPT_COMMAND = "evaluate.py --ckpt"
PREDICTIONS_COMMAND = "evaluate.py --predictions"
MARKER_KEY = "evaluation"
MAX_METRICS_BYTES = 64 * 2**20   # a metrics file larger than this is not one of ours

# the identity's keys, in the order a difference is reported, and how a message names them
_LABELS = {"command": "command", "checkpoint": "workdir", "predictions": "prediction file",
           "step": "step", "split": "split", "data_root": "data root", "classes": "class list",
           "protocol": "protocol", "relation_score_threshold": "relation score threshold"}


def _tag(text: str) -> str:
    """``text`` as a piece of a file name: runs of other characters than letters, digits,
    ``.``, ``-`` and ``_`` become ``-``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.") or "-"


def settings_suffix(protocol: str = OURS, split: str = "test", step: int | None = None,
                    data_root=None, relation_score_threshold: float = RELATION_SCORE_THRESHOLD,
                    ) -> str:
    """``""`` for the default settings, else ``"_authors_trainval_step2_VMRD_rel0.3"``-like."""
    parts = []
    if protocol != OURS:
        parts.append(_tag(protocol))
    if split != "test":
        parts.append(_tag(split))
    if step is not None:
        parts.append(f"step{int(step)}")
    if data_root:
        parts.append(_tag(os.path.basename(os.path.abspath(os.fspath(data_root)))))
    if float(relation_score_threshold) != RELATION_SCORE_THRESHOLD:
        parts.append(f"rel{float(relation_score_threshold):g}")
    return "".join(f"_{p}" for p in parts)


def checkpoint_folder(workdir, protocol: str = OURS, split: str = "test",
                      step: int | None = None, data_root=None,
                      relation_score_threshold: float = RELATION_SCORE_THRESHOLD) -> Path:
    """``evaluate.py --ckpt``'s default folder: ``workdir/eval`` + :func:`settings_suffix`."""
    return Path(workdir) / ("eval" + settings_suffix(protocol, split, step, data_root,
                                                    relation_score_threshold))


def metrics_path(predictions, protocol: str = OURS, split: str = "test",
                 relation_score_threshold: float = RELATION_SCORE_THRESHOLD) -> Path:
    """``evaluate.py --predictions``'s default metrics file, beside ``predictions``."""
    p = Path(predictions)
    suffix = settings_suffix(protocol, split, None, None, relation_score_threshold)
    return p.with_name(f"{p.stem}_metrics{suffix}.json")


def _relative(target, output_folder) -> str:
    return os.path.relpath(os.path.abspath(os.fspath(target)),
                           os.path.abspath(os.fspath(output_folder)))


def checkpoint_identity(workdir, folder, step: int | None, split: str, data_root,
                        protocol: str, relation_score_threshold: float) -> dict:
    """The identity of an ``evaluate.py --ckpt`` evaluation written into ``folder``."""
    return {"command": CKPT_COMMAND, "checkpoint": _relative(workdir, folder),
            "step": "latest" if step is None else int(step), "split": str(split),
            "data_root": None if not data_root else os.path.abspath(os.fspath(data_root)),
            "protocol": protocol, "relation_score_threshold": float(relation_score_threshold)}


def predictions_identity(predictions, out, data_root, split: str, classes: str, protocol: str,
                         relation_score_threshold: float) -> dict:
    """The identity of an ``evaluate.py --predictions`` evaluation written to file ``out``."""
    return {"command": PREDICTIONS_COMMAND,
            "predictions": _relative(predictions, os.path.dirname(os.path.abspath(out))),
            "data_root": os.path.abspath(os.fspath(data_root)), "split": str(split),
            "classes": classes, "protocol": protocol,
            "relation_score_threshold": float(relation_score_threshold)}


def read_marker(metrics_file) -> dict | None:
    """The ``"evaluation"`` record of a metrics JSON, or None (missing, unreadable, too large,
    not a metrics file of evaluate.py)."""
    try:
        path = Path(metrics_file)
        if not path.is_file() or path.stat().st_size > MAX_METRICS_BYTES:
            return None
        record = json.loads(path.read_text(encoding="utf-8")).get(MARKER_KEY)
    except (OSError, ValueError, AttributeError, RecursionError):
        return None
    return record if isinstance(record, dict) and "command" in record else None


def _difference(old: dict, new: dict) -> str:
    def shown(key, value):
        if value is None and key == "data_root":
            return "the training config's"
        if value == "latest" and key == "step":
            return "the latest"
        return str(value)

    for key, label in _LABELS.items():
        if old.get(key) != new.get(key):
            return (f"its {label} is {shown(key, old.get(key))}, this one's "
                    f"{shown(key, new.get(key))}")
    return "it was written by another evaluation"


def _same(old: dict, new: dict) -> bool:
    return {k: old.get(k) for k in _LABELS} == {k: new.get(k) for k in _LABELS}


def checkpoint_folder_problem(folder, identity: dict, flag: str | None = "--out") -> str | None:
    """Why ``evaluate.py --ckpt`` may not write its folder ``folder`` for the evaluation
    ``identity`` (one line, naming ``flag`` or, when None, starting with the path), or None
    (a new or empty folder, or one this evaluation wrote before, which is replaced whole)."""
    text = os.fspath(folder)
    folder = Path(text)

    def not_made_here(p: Path) -> str | None:
        marker = read_marker(p / "metrics.json")
        if marker is None or marker.get("command") != CKPT_COMMAND:
            return f"no metrics.json written by {CKPT_COMMAND}"
        pictures = marker.get("pictures")
        pictures = pictures if isinstance(pictures, list) else []
        own = {"metrics.json", "predictions.json", *(n for n in pictures if isinstance(n, str))}
        held = foreign_entries(p, lambda n: n in own)
        return None if held is None else f"{held}, which {CKPT_COMMAND} does not write"

    label = f"{flag} {text}" if flag else text
    try:   # its own folder, with the user's files in it
        marker = (read_marker(folder / "metrics.json")
                  if folder.is_dir() and not folder.is_symlink() else None)
        why = not_made_here(folder) if marker is not None else None
    except (OSError, ValueError):   # output_folder_problem names what is wrong with the path
        marker = why = None
    if marker is not None and marker.get("command") == CKPT_COMMAND and why is not None:
        return (f"{label}: {why.replace('it holds', 'holds', 1)}; move them away, or name "
                "another folder for this evaluation with --out")
    problem = output_folder_problem(text, not_made_here, "evaluation", flag)
    if problem is not None:
        return problem if flag else problem.replace("so name a new folder",
                                                    "so name a new folder with --out")
    if marker is not None and not _same(marker, identity):
        return (f"{label}: holds another evaluation ({_difference(marker, identity)}); name a "
                "folder for this one with --out")
    return None


def metrics_file_problem(out, identity: dict, flag: str | None = "--out") -> str | None:
    """Why ``evaluate.py --predictions`` may not write the metrics file ``out`` for the
    evaluation ``identity`` (one line), or None (a new file, or one this evaluation wrote
    before, which is replaced atomically)."""
    text = os.fspath(out)
    label = f"{flag} {text}" if flag else f"metrics file {text}"
    if not text:
        return f"{label}: an empty path; name a file"
    if "\0" in text:
        return f"{flag or 'metrics file'} {text!r}: not a usable path (it holds a NUL character)"
    try:
        return _metrics_file_problem(text, label, identity)
    except (OSError, ValueError) as e:   # an embedded NUL, a name too long, ...
        return f"{label}: not a usable path ({getattr(e, 'strerror', None) or e})"


def _metrics_file_problem(text: str, label: str, identity: dict) -> str | None:
    p = Path(text)
    if text.endswith(("/", os.sep)) or p.is_dir():
        return f"{label}: is a directory (name a file to write)"
    parent = p.absolute().parent
    while not os.path.lexists(parent):
        parent = parent.parent
    if parent.is_symlink() and not parent.exists():
        return f"{label}: {parent} is a broken symbolic link"
    if not parent.is_dir():
        return f"{label}: {parent} is a file, so nothing can be written under it"
    if not p.exists():
        why = cannot_create_in(parent)
        return None if why is None else f"{label}: cannot create a file in {parent} ({why})"
    marker = read_marker(p)
    if marker is None or marker.get("command") != PREDICTIONS_COMMAND:
        return (f"{label}: a file that {PREDICTIONS_COMMAND} did not write (no metrics of one "
                "in it); name a new file")
    if not _same(marker, identity):
        return (f"{label}: holds another evaluation's metrics ({_difference(marker, identity)});"
                " name a file for this one with --out")
    return None
