"""The evaluated split's records, read with the checks evaluation needs before the slow work.

``read_split_records(root, split, classes)`` reads ``ImageSets/Main/<split>.txt`` of a
VMRD-layout root through ``data.vmrd.VMRDReader`` (docs/data.md) and raises ``SplitError`` (a
``ValueError`` whose message is one sentence naming the file) where evaluating would fail
later or be wrong:

* an image id listed twice: each image is one entry of the metrics, so a repeated id is
  reported with the lines it is on instead of being scored twice or rejected after inference;
* a number the reader cannot hold (``OverflowError``, e.g. a node id of 2^31 or more where the
  reader keeps int32): reported with the image's annotation file.

The reader's own problems (``VMRDFormatError``, also a ``ValueError``) pass through unchanged.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from mtgrasp_jax.data.record import SceneRecord


class SplitError(ValueError):
    """A split that cannot be evaluated; the message names the file."""


def split_file(root, split: str) -> Path:
    return Path(root) / "ImageSets" / "Main" / f"{split}.txt"


def repeated_id_message(where, ids: Sequence[str], lines: Sequence[int] | None = None):
    """One sentence about the first id that ``ids`` holds more than once, or None."""
    counts = Counter(ids)
    repeated = [i for i in ids if counts[i] > 1]
    if not repeated:
        return None
    first = repeated[0]
    at = [k for k, i in enumerate(ids) if i == first]
    pos = (f"lines {', '.join(str(lines[k]) for k in at)}" if lines is not None
           else f"entries {', '.join(str(k + 1) for k in at)}")
    more = len(set(repeated)) - 1
    return (f"{where}: image {first} is listed {len(at)} times ({pos}); each image can be "
            "evaluated once" + (f" ({more} more {'id is' if more == 1 else 'ids are'} "
                                f"repeated)" if more else ""))


def check_unique_ids(records: Sequence[SceneRecord], where: str) -> None:
    """``SplitError`` naming ``where`` when two records share an image id."""
    msg = repeated_id_message(where, [r.image_id for r in records])
    if msg:
        raise SplitError(msg)


def _line_numbers(path: Path) -> list[int]:
    """The 1-based line of each id ``VMRDReader.split_ids`` returns (blank lines skipped)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError):
        return []
    return [n for n, ln in enumerate(text.splitlines(), 1) if ln.strip()]


def read_split_records(root, split: str, classes: Sequence[str],
                       strict: bool = True) -> list[SceneRecord]:
    """The split's records in file order (module docstring for the checks).

    ``strict=False`` skips images with problems as ``VMRDReader`` does.
    """
    from mtgrasp_jax.data.vmrd import VMRDReader

    reader = VMRDReader(root, classes=classes, strict=strict)
    ids = reader.split_ids(split)
    path = split_file(root, split)
    lines = _line_numbers(path)
    msg = repeated_id_message(path, ids, lines if len(lines) == len(ids) else None)
    if msg:
        raise SplitError(msg)
    records = []
    for image_id in ids:
        try:
            rec = reader.read_record(image_id)
        except OverflowError as e:
            xml = Path(root) / "Annotations" / f"{image_id}.xml"
            raise SplitError(f"{xml}: a number is too large for the reader ({e})") from None
        if rec is not None:
            records.append(rec)
    return records
