"""The evaluated split's records, read before the slow work starts.

``read_split_records(root, split, classes)`` reads ``ImageSets/Main/<split>.txt`` of a
VMRD-layout root through ``data.vmrd.VMRDReader`` (docs/data.md). The reader's problems
(``VMRDFormatError``, a ``ValueError`` whose message names the file and line: an id listed twice,
a number beyond the stored dtype, ...) stop evaluation before the first image is scored.
"""

from __future__ import annotations

from collections.abc import Sequence

from mtgrasp_jax.data.record import SceneRecord


def read_split_records(root, split: str, classes: Sequence[str],
                       strict: bool = True) -> list[SceneRecord]:
    """The split's records in file order; ``strict=False`` skips images with problems as
    ``VMRDReader`` does."""
    from mtgrasp_jax.data.vmrd import VMRDReader

    return VMRDReader(root, classes=classes, strict=strict).read_split(split)
