"""What the converted weights must fill: the archs, the parts, the Flax variable shapes.

Shared by the conversion (:mod:`.convert`), the ``.npz`` files (:mod:`.store`) and applying
weights to a network (:mod:`.apply`). The shapes come from the models themselves
(:mod:`mtgrasp_jax.layers.resnet`, through ``jax.eval_shape``; imported only when asked for).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

ARCHS = {"resnet101": 101, "resnet50": 50, "resnet18": 18}
PARTS = ("backbone", "conv5")
COLLECTIONS = ("params", "frozen")

Tree = dict[str, Any]


class WeightsError(ValueError):
    """A weights file does not fit the model (the message lists every problem)."""


def few(names: list[str], n: int = 3) -> str:
    """The first ``n`` names, then how many more: ``'a, b, c and 5 more'``."""
    head = ", ".join(names[:n])
    return head + (f" and {len(names) - n} more" if len(names) > n else "")


def key_lists(*groups: tuple[str, list[str]]) -> str:
    """``'missing: a, b, c and 5 more; unexpected: d'`` for the non-empty ``(title, keys)``
    groups (:func:`few` of each): the keys of a one-line message."""
    return "; ".join(f"{title}: {few(items)}" for title, items in groups if items)


def value_problems(arrays: Iterable[tuple[str, Any]]) -> list[str]:
    """One line per kind of bad value among ``(key, array)`` pairs, in key order: arrays that
    are not floating point (integers, booleans, strings, objects: a weights file holds floats;
    an integer one is refused rather than cast), non-finite values, and negative values in a
    BatchNorm ``running_var`` (a variance; ``sqrt(var + eps)`` of a negative one is NaN).
    Each line counts the keys and names the first few; empty when every array is fine."""
    dtypes: dict[str, list[str]] = {}
    nonfinite, negative = [], []
    for key, value in arrays:
        arr = np.asarray(value)
        if arr.dtype.kind != "f":
            dtypes.setdefault(str(arr.dtype), []).append(key)
            continue
        if not np.all(np.isfinite(arr)):
            nonfinite.append(key)
        elif key.endswith("running_var") and arr.size and float(arr.min()) < 0:
            negative.append(key)
    lines = []
    if dtypes:
        n = sum(len(v) for v in dtypes.values())
        kinds = ", ".join(f"{d}: {few(keys)}" for d, keys in sorted(dtypes.items()))
        lines.append(f"{n} key(s) hold values that are not floating point ({kinds}); weights "
                     "are floats and are not cast from other types")
    if nonfinite:
        lines.append(f"{len(nonfinite)} key(s) hold non-finite values ({few(nonfinite)})")
    if negative:
        lines.append(f"{len(negative)} BatchNorm running_var key(s) hold negative variances "
                     f"({few(negative)})")
    return lines


def arch_depth(arch: str) -> int:
    """'resnet101' -> 101 etc.; WeightsError for anything else."""
    if arch not in ARCHS:
        raise WeightsError(f"unknown arch {arch!r}; expected one of {sorted(ARCHS)}")
    return ARCHS[arch]


def depth_arch(depth: int | str) -> str:
    """101 -> 'resnet101' (the inverse of :func:`arch_depth`)."""
    from mtgrasp_jax.layers.resnet import canonical_depth

    d = canonical_depth(depth)
    for a, v in ARCHS.items():
        if v == d:
            return a
    raise WeightsError(f"no pretrained arch for depth {depth!r}")


def model_shapes(arch: str, style: str = "torchvision") -> dict[str, Tree]:
    """Shapes of the Flax variables the weights must fill, from the models themselves.

    Returns ``{'backbone': {'params': ..., 'frozen': ...}, 'conv5': {...}}`` of nested dicts
    whose leaves are shape tuples (``jax.eval_shape``; nothing is computed).
    """
    import jax
    import jax.numpy as jnp

    from mtgrasp_jax.layers.resnet import ResNetC4, ResNetConv5Head, out_channels

    depth = arch_depth(arch)
    c4, _ = out_channels(depth)
    key = jax.random.key(0)
    bb = jax.eval_shape(
        ResNetC4(depth=depth, style=style).init, key, jnp.zeros((1, 64, 64, 3), jnp.float32)
    )
    c5 = jax.eval_shape(
        ResNetConv5Head(depth=depth, style=style).init, key, jnp.zeros((1, 7, 7, c4), jnp.float32)
    )
    out = {}
    for part, v in (("backbone", bb), ("conv5", c5)):
        out[part] = {c: jax.tree.map(lambda s: tuple(s.shape), dict(v[c])) for c in COLLECTIONS}
    return out


def flatten_tree(tree: Mapping, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    """Nested mappings -> ``{path tuple: leaf}``."""
    out: dict[tuple[str, ...], Any] = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(flatten_tree(v, prefix + (str(k),)))
        else:
            out[prefix + (str(k),)] = v
    return out


def unflatten_tree(flat: Mapping[tuple[str, ...], Any]) -> Tree:
    """The inverse of :func:`flatten_tree` (nested plain dicts)."""
    out: Tree = {}
    for path, v in flat.items():
        d = out
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = v
    return out
