"""The converted-weights ``.npz`` file: :func:`save_weights` and :func:`load_backbone_weights`.

One array per leaf under the key ``{part}/{collection}/{module path}/{leaf}``, e.g.
``backbone/params/layer3/block_5/conv2/kernel`` or
``conv5/frozen/layer4/block_0/downsample_bn/var``, all float32; plus 0-d string arrays
``__meta__/format`` (``mtgrasp_jax.resnet_weights/1``), ``__meta__/arch``, ``__meta__/style`` and
``__meta__/source`` (the source file's base name). Written atomically (``mtgrasp_jax.atomic``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np

from mtgrasp_jax.atomic import atomic_path
from mtgrasp_jax.weights.layout import (
    COLLECTIONS,
    PARTS,
    Tree,
    WeightsError,
    arch_depth,
    flatten_tree,
    model_shapes,
    unflatten_tree,
)

FORMAT = "mtgrasp_jax.resnet_weights/1"
META_PREFIX = "__meta__/"


def _flat_npz_dict(converted: Mapping[str, Tree]) -> dict[str, np.ndarray]:
    out = {}
    for part in PARTS:
        for path, v in flatten_tree(converted[part]).items():
            out["/".join((part,) + path)] = np.asarray(v, np.float32)
    return out


def save_weights(
    converted: Mapping[str, Tree],
    out: str | os.PathLike,
    *,
    arch: str,
    style: str,
    source: str = "",
) -> str:
    """Write converted weights + metadata to ``out`` (.npz) atomically; returns the path.

    ``out`` is written as given (no ``.npz`` is appended); nothing is left half-written.
    """
    out = os.fspath(out)
    arrays = _flat_npz_dict(converted)
    meta = {"format": FORMAT, "arch": arch, "style": style, "source": os.path.basename(source)}
    for k, v in meta.items():
        arrays[META_PREFIX + k] = np.array(str(v))
    with atomic_path(out) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)
    return out


def load_backbone_weights(path: str | os.PathLike) -> tuple[dict[str, Tree], dict[str, str]]:
    """Read a file written by :func:`save_weights` / the CLI.

    Returns ``(converted, meta)``: ``converted`` as from :func:`convert_state_dict` (numpy
    float32); ``meta`` = ``{'format', 'arch', 'style', 'source'}``. Check the style and arch
    against the model config with :func:`check_compatible`. Every array is checked against
    the shapes of the model built for ``meta['arch']``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise WeightsError(f"no such weights file: {path}")
    with np.load(path, allow_pickle=False) as z:
        files = list(z.files)
        meta = {k[len(META_PREFIX) :]: str(z[k]) for k in files if k.startswith(META_PREFIX)}
        if meta.get("format") != FORMAT:
            raise WeightsError(
                f"{path}: not a converted weights file (format {meta.get('format')!r}, "
                f"expected {FORMAT!r}); convert with `python -m mtgrasp_jax.weights convert`"
            )
        flat = {p: {} for p in PARTS}
        unexpected = []
        for k in files:
            if k.startswith(META_PREFIX):
                continue
            parts = tuple(k.split("/"))
            if parts[0] not in PARTS or len(parts) < 3 or parts[1] not in COLLECTIONS:
                unexpected.append(k)
                continue
            flat[parts[0]][parts[1:]] = z[k]
    arch_depth(meta.get("arch", "<none>"))
    expected = model_shapes(meta["arch"])
    problems = [f"unexpected key {k}" for k in unexpected]
    for part in PARTS:
        want = flatten_tree(expected[part])
        have = flat[part]
        for p in sorted(set(want) | set(have)):
            name = "/".join((part,) + p)
            if p not in have:
                problems.append(f"missing {name} (expected shape {want[p]})")
            elif p not in want:
                problems.append(f"unexpected key {name}")
            elif tuple(have[p].shape) != tuple(want[p]):
                problems.append(
                    f"wrong shape {name}: expected {want[p]}, found {tuple(have[p].shape)}"
                )
    if problems:
        raise WeightsError(
            f"{path} (arch {meta['arch']}) is inconsistent:\n  " + "\n  ".join(problems)
        )
    converted = {
        p: unflatten_tree({k: np.asarray(v, np.float32) for k, v in flat[p].items()}) for p in PARTS
    }
    return converted, meta
