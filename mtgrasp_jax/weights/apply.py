"""Put converted weights into a network's variables (:func:`apply_pretrained_to_network`).

The ``backbone`` part of a converted file goes to the backbone module, its ``conv5`` part to
every ResNet conv5 head (the object head and the relation branches); :func:`check_compatible`
first checks the file's arch and style against the config.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mtgrasp_jax.weights.layout import (
    Tree,
    WeightsError,
    depth_arch,
    flatten_tree,
    unflatten_tree,
)
from mtgrasp_jax.weights.store import load_backbone_weights


def check_compatible(meta: Mapping[str, str], *, depth: int | str, style: str) -> None:
    """Raise WeightsError unless the weights' arch and style match the model config."""
    problems = []
    want_arch = depth_arch(depth)
    if meta.get("arch") != want_arch:
        problems.append(f"the weights are {meta.get('arch')}, the config asks for {want_arch}")
    if meta.get("style") != style:
        problems.append(
            f"the weights are {meta.get('style')}-style, the config's backbone style is {style} "
            "(the style sets the stride placement and the input normalisation)"
        )
    if problems:
        raise WeightsError("pretrained weights do not match the config: " + "; ".join(problems))


def apply_pretrained(
    variables: Mapping[str, Any],
    pretrained: Mapping[str, Tree],
    prefix: Sequence[str] = (),
    *,
    strict: bool = True,
) -> dict[str, Any]:
    """Return a copy of ``variables`` with the subtree at ``prefix`` replaced by ``pretrained``.

    Args:
      variables: Flax variables, e.g. ``{'params': {...}, 'frozen': {...}}`` of the whole model.
      pretrained: ``{'params': {...}, 'frozen': {...}}`` for one module, e.g.
        ``converted['backbone']`` or ``converted['conv5']``.
      prefix: module path of that module inside ``variables[collection]``, e.g.
        ``('backbone',)`` or ``('object_head', 'conv5')``; ``()`` for the module itself.
      strict: also require every leaf of the target subtree to be covered.

    Each replaced leaf keeps the target's dtype (jax array). Raises WeightsError listing every
    missing target, uncovered leaf and shape mismatch.
    """
    import jax.numpy as jnp

    prefix = tuple(prefix)
    problems = []
    new_flat: dict[str, dict[tuple[str, ...], Any]] = {}
    for coll, tree in pretrained.items():
        target = variables.get(coll)
        for k in prefix:
            target = target.get(k) if isinstance(target, Mapping) else None
        where = "/".join((coll,) + prefix)
        if not isinstance(target, Mapping):
            problems.append(f"the model has no variables at {where}")
            continue
        have = flatten_tree(target)
        src = flatten_tree(tree)
        for p in sorted(set(have) | set(src)):
            name = "/".join((coll,) + prefix + p)
            if p not in have:
                problems.append(f"{name}: in the weights, not in the model")
            elif p not in src:
                if strict:
                    problems.append(f"{name}: in the model, not in the weights")
            elif tuple(np.shape(src[p])) != tuple(np.shape(have[p])):
                problems.append(
                    f"{name}: model shape {tuple(np.shape(have[p]))}, "
                    f"weights shape {tuple(np.shape(src[p]))}"
                )
        new_flat[coll] = {p: jnp.asarray(src[p], dtype=have[p].dtype) for p in src if p in have}
    if problems:
        raise WeightsError(
            "pretrained weights do not fit the model (is the config's depth right?):\n  "
            + "\n  ".join(problems)
        )
    out = {c: v for c, v in variables.items()}
    for coll, repl in new_flat.items():
        flat = flatten_tree(out[coll])
        for p, v in repl.items():
            flat[prefix + p] = v
        out[coll] = unflatten_tree(flat)
    return out


def conv5_module_names(params: Mapping[str, Any]) -> list[str]:
    """Top-level modules of ``params`` that are conv5 heads (their only child is 'layer4')."""
    return sorted(k for k, v in params.items() if isinstance(v, Mapping) and set(v) == {"layer4"})


def apply_pretrained_to_network(
    params: Mapping[str, Any],
    frozen: Mapping[str, Any],
    path: str | os.PathLike,
    backbone_cfg: Any,
    *,
    backbone_name: str = "backbone",
    conv5_names: Sequence[str] | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Load a converted file into a whole network's ``params`` and ``frozen`` collections.

    ``backbone_cfg``: the config's ``model.backbone`` (its ``depth`` and ``style`` must match
    the file's metadata). The ``backbone`` part goes to ``backbone_name``; the ``conv5`` part to
    every module in ``conv5_names`` (default: every top-level module whose only child is
    ``layer4``, i.e. each ResNetConv5Head: the object head and the three relation branches;
    none with "mlp" RoI heads). Returns new ``(params, frozen)``; WeightsError on any mismatch.
    """
    converted, meta = load_backbone_weights(path)
    check_compatible(meta, depth=backbone_cfg.depth, style=backbone_cfg.style)
    names = list(conv5_names) if conv5_names is not None else conv5_module_names(params)
    # No conv5 head at all (``roi.head`` and ``relation.head`` both "mlp"): only the backbone
    # part is used; the file's layer4 is left unused.
    v = {"params": params, "frozen": frozen}
    v = apply_pretrained(v, converted["backbone"], (backbone_name,))
    for n in names:
        v = apply_pretrained(v, converted["conv5"], (n,))
    return v["params"], v["frozen"]
