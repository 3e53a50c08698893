"""Convert ImageNet ResNet weights (torchvision key names) to the Flax backbone and conv5 head.

CLI::

    python -m mtgrasp_jax.weights convert SRC --arch resnet101 --style caffe --out backbone.npz
    python -m mtgrasp_jax.weights info backbone.npz

SRC is a PyTorch state dict (``.pth`` / ``.pt``, needs torch: ``pip install torch==2.13.0`` or the
``[torch]`` extra) or an ``.npz`` holding the same keys (``conv1.weight``, ``bn1.weight``,
``bn1.bias``, ``bn1.running_mean``, ``bn1.running_var``, ``layer1.0.conv1.weight``, ...,
``layer1.0.downsample.0.weight``, ``layer1.0.downsample.1.*``, ``layer4.*``, ``fc.*``).
torchvision's ``resnet101-*.pth`` and the caffe-style ``resnet101_caffe.pth`` used by
Faster R-CNN code share these names; they differ in where the stride sits and in the input
normalisation, which is why ``--style`` must be given and is stored with the weights.

Mapping (torch -> Flax; see :mod:`mtgrasp_jax.model.resnet` for the module layout):

* ``conv1``/``bn1`` -> ``stem/conv1``, ``stem/bn1``;
* ``layer{k}.{j}.conv{n}`` / ``bn{n}`` -> ``layer{k}/block_{j}/conv{n}`` / ``bn{n}``;
* ``layer{k}.{j}.downsample.0`` / ``.1`` -> ``layer{k}/block_{j}/downsample_conv`` / ``_bn``;
* conv ``weight`` (O, I, kh, kw) -> ``kernel`` (kh, kw, I, O) in collection ``params``;
* BN ``weight, bias, running_mean, running_var`` -> ``scale, bias, mean, var`` in ``frozen``;
* layer1..layer3 form the ``backbone`` part, layer4 the ``conv5`` part (to initialise the object
  head and the relation branches); ``fc.*`` and ``*.num_batches_tracked`` are ignored.
* A file whose BatchNorms carry no running statistics at all (affine only) gets mean 0 and
  var 1 - eps, so that the frozen BN is exactly ``x * scale + bias``.

Output ``.npz`` (written atomically): one array per leaf under the key
``{part}/{collection}/{module path}/{leaf}``, e.g. ``backbone/params/layer3/block_5/conv2/kernel``
or ``conv5/frozen/layer4/block_0/downsample_bn/var``, all float32; plus 0-d string arrays
``__meta__/format`` (``mtgrasp_jax.resnet_weights/1``), ``__meta__/arch``, ``__meta__/style`` and
``__meta__/source`` (the source file's base name).

Library: :func:`convert_state_dict`, :func:`read_state_dict`, :func:`save_weights`,
:func:`load_backbone_weights`, :func:`check_compatible`, :func:`apply_pretrained`.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

FORMAT = "mtgrasp_jax.resnet_weights/1"
ARCHS = {"resnet101": 101, "resnet50": 50, "resnet18": 18}
PARTS = ("backbone", "conv5")
COLLECTIONS = ("params", "frozen")
META_PREFIX = "__meta__/"
_BN_TORCH = {"scale": "weight", "bias": "bias", "mean": "running_mean", "var": "running_var"}
_TORCH_BN = {v: k for k, v in _BN_TORCH.items()}
_STATS = ("mean", "var")

Tree = dict[str, Any]


class WeightsError(ValueError):
    """A weights file does not fit the model (the message lists every problem)."""


# --------------------------------------------------------------------------- expected layout


def arch_depth(arch: str) -> int:
    """'resnet101' -> 101 etc.; WeightsError for anything else."""
    if arch not in ARCHS:
        raise WeightsError(f"unknown arch {arch!r}; expected one of {sorted(ARCHS)}")
    return ARCHS[arch]


def depth_arch(depth: int | str) -> str:
    """101 -> 'resnet101' (the inverse of :func:`arch_depth`)."""
    from mtgrasp_jax.model.resnet import canonical_depth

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

    from mtgrasp_jax.model.resnet import ResNetC4, ResNetConv5Head, out_channels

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


def _flatten(tree: Mapping, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    out: dict[tuple[str, ...], Any] = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, prefix + (str(k),)))
        else:
            out[prefix + (str(k),)] = v
    return out


def _unflatten(flat: Mapping[tuple[str, ...], Any]) -> Tree:
    out: Tree = {}
    for path, v in flat.items():
        d = out
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = v
    return out


def _torch_module(path: tuple[str, ...]) -> str:
    """Flax module path (without collection / leaf) -> torch module name."""
    if path[0] == "stem":
        if len(path) != 2:
            raise AssertionError(path)
        return path[1]  # conv1 / bn1
    layer, block, mod = path
    j = block.removeprefix("block_")
    mod = {"downsample_conv": "downsample.0", "downsample_bn": "downsample.1"}.get(mod, mod)
    return f"{layer}.{j}.{mod}"


def expected_torch_keys(arch: str) -> dict[str, tuple[str, str, tuple[str, ...], tuple]]:
    """torch key -> (part, collection, Flax path incl. leaf, expected torch shape)."""
    out = {}
    for part, colls in model_shapes(arch).items():
        for coll, tree in colls.items():
            for path, shape in _flatten(tree).items():
                mod = _torch_module(path[:-1])
                if coll == "params":
                    if path[-1] != "kernel":
                        raise AssertionError(path)
                    kh, kw, ci, co = shape
                    out[f"{mod}.weight"] = (part, coll, path, (co, ci, kh, kw))
                else:
                    out[f"{mod}.{_BN_TORCH[path[-1]]}"] = (part, coll, path, tuple(shape))
    return out


# --------------------------------------------------------------------------- conversion


def _is_ignored(key: str) -> bool:
    return key.startswith("fc.") or key.endswith(".num_batches_tracked")


def _strip_prefix(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    keys = list(state_dict)
    for p in ("module.", "model.", "backbone.", "body."):
        if keys and all(k.startswith(p) for k in keys):
            return _strip_prefix({k[len(p) :]: v for k, v in state_dict.items()})
    return dict(state_dict)


def _guess_arch(keys: Sequence[str]) -> str:
    n3 = {m.group(1) for k in keys if (m := re.match(r"layer3\.(\d+)\.", k))}
    bottleneck = any(re.match(r"layer1\.0\.conv3\.", k) for k in keys)
    if not n3:
        return "no layer3 keys: not a torchvision-style ResNet state dict?"
    guess = {(True, 23): "resnet101", (True, 6): "resnet50", (False, 2): "resnet18"}
    g = guess.get((bottleneck, len(n3)))
    kind = "bottleneck" if bottleneck else "basic"
    return f"the file has {len(n3)} {kind} blocks in layer3" + (f" (looks like {g})" if g else "")


def convert_state_dict(state_dict: Mapping[str, Any], arch: str, style: str) -> dict[str, Tree]:
    """torchvision-named ResNet state dict -> Flax variables of the backbone and conv5 head.

    Args:
      state_dict: key -> array-like (numpy arrays; anything ``np.asarray`` accepts).
      arch: 'resnet101' | 'resnet50' | 'resnet18'.
      style: 'caffe' | 'torchvision' (not visible in the weights; must match the config).

    Returns:
      ``{'backbone': {'params': ..., 'frozen': ...}, 'conv5': {'params': ..., 'frozen': ...}}``,
      nested dicts of float32 numpy arrays laid out exactly like ``ResNetC4(...).init(...)`` and
      ``ResNetConv5Head(...).init(...)``.

    Raises:
      WeightsError listing every missing, unexpected and mis-shaped key (and non-finite values).
    """
    from mtgrasp_jax.model.resnet import BN_EPS, STYLES

    if style not in STYLES:
        raise WeightsError(f"unknown style {style!r}; expected one of {STYLES}")
    expected = expected_torch_keys(arch)
    sd = _strip_prefix(state_dict)
    affine_only = not any(k.endswith((".running_mean", ".running_var")) for k in sd)

    missing, shapes, bad_values = [], [], []
    flat: dict[str, dict[tuple[str, ...], np.ndarray]] = {p: {} for p in PARTS}
    for key, (part, coll, path, shape) in expected.items():
        if key not in sd:
            if affine_only and coll == "frozen" and path[-1] in _STATS:
                fill = 0.0 if path[-1] == "mean" else 1.0 - BN_EPS
                flat[part][(coll,) + path] = np.full(shape, fill, np.float32)
                continue
            missing.append(f"{key} (expected shape {shape})")
            continue
        arr = np.asarray(sd[key])
        if tuple(arr.shape) != shape:
            shapes.append(f"{key}: expected {shape}, found {tuple(arr.shape)}")
            continue
        arr = arr.astype(np.float32)
        if not np.all(np.isfinite(arr)):
            bad_values.append(key)
        if coll == "params":
            arr = np.transpose(arr, (2, 3, 1, 0))  # OIHW -> HWIO
        flat[part][(coll,) + path] = np.ascontiguousarray(arr)
    unexpected = sorted(k for k in sd if k not in expected and not _is_ignored(k))

    if missing or shapes or unexpected or bad_values:
        lines = [
            f"state dict does not fit arch={arch}: {len(missing)} missing, "
            f"{len(unexpected)} unexpected, {len(shapes)} mis-shaped keys"
            + (f", {len(bad_values)} with non-finite values" if bad_values else "")
            + f"; {_guess_arch(list(sd))}"
        ]
        for title, items in (
            ("missing", missing),
            ("unexpected", unexpected),
            ("wrong shape", shapes),
            ("non-finite values", bad_values),
        ):
            if items:
                lines.append(f"{title}:")
                lines.extend(f"  {s}" for s in items)
        raise WeightsError("\n".join(lines))
    return {p: _unflatten(flat[p]) for p in PARTS}


# --------------------------------------------------------------------------- files


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a ``.npz`` (torch key names) or a PyTorch ``.pth``/``.pt``/``.bin`` state dict."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise WeightsError(f"no such file: {path}")
    if path.endswith(".npz"):
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    if not path.endswith((".pth", ".pt", ".bin", ".pkl")):
        raise WeightsError(f"{path}: expected a .pth/.pt (PyTorch) or .npz state dict")
    try:
        import torch
    except ImportError as e:
        raise WeightsError(
            f"reading the PyTorch file {path} needs torch: pip install torch==2.13.0 "
            "(or pip install 'mtgrasp-jax[torch]'); or, where torch is installed, save the "
            "state dict as .npz: np.savez('w.npz', **{k: v.numpy() for k, v in sd.items()})"
        ) from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # report any unpickling failure clearly
        raise WeightsError(f"{path}: torch.load failed ({e}); expected a plain state dict") from e
    for k in ("state_dict", "model", "model_state_dict"):
        if isinstance(obj, Mapping) and isinstance(obj.get(k), Mapping):
            obj = obj[k]
            break
    if not isinstance(obj, Mapping):
        raise WeightsError(f"{path}: expected a state dict (mapping), found {type(obj).__name__}")
    out = {}
    for k, v in obj.items():
        if hasattr(v, "detach"):
            v = v.detach().cpu()
            v = v.float().numpy() if v.is_floating_point() else v.numpy()
        out[str(k)] = np.asarray(v)
    return out


def _flat_npz_dict(converted: Mapping[str, Tree]) -> dict[str, np.ndarray]:
    out = {}
    for part in PARTS:
        for path, v in _flatten(converted[part]).items():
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
    """Write converted weights + metadata to ``out`` (.npz) atomically; returns the path."""
    out = os.fspath(out)
    arrays = _flat_npz_dict(converted)
    meta = {"format": FORMAT, "arch": arch, "style": style, "source": os.path.basename(source)}
    for k, v in meta.items():
        arrays[META_PREFIX + k] = np.array(str(v))
    d = os.path.dirname(os.path.abspath(out))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=d)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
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
        want = _flatten(expected[part])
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
        p: _unflatten({k: np.asarray(v, np.float32) for k, v in flat[p].items()}) for p in PARTS
    }
    return converted, meta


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
        have = _flatten(target)
        src = _flatten(tree)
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
        flat = _flatten(out[coll])
        for p, v in repl.items():
            flat[prefix + p] = v
        out[coll] = _unflatten(flat)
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

    ``backbone_cfg`` needs ``depth`` and ``style`` (item or attribute access); they must match
    the file's metadata. The ``backbone`` part goes to ``backbone_name``; the ``conv5`` part to
    every module in ``conv5_names`` (default: every top-level module whose only child is
    ``layer4``, i.e. each ResNetConv5Head: the object head and the three relation branches;
    none with "mlp" RoI heads). Returns new ``(params, frozen)``; WeightsError on any mismatch.
    """
    get = (
        (lambda k: backbone_cfg[k])
        if isinstance(backbone_cfg, Mapping)
        else (lambda k: getattr(backbone_cfg, k))
    )
    converted, meta = load_backbone_weights(path)
    check_compatible(meta, depth=get("depth"), style=get("style"))
    names = list(conv5_names) if conv5_names is not None else conv5_module_names(params)
    # No conv5 head at all (``roi.head`` and ``relation.head`` both "mlp"): only the backbone
    # part is used; the file's layer4 is left unused.
    v = {"params": params, "frozen": frozen}
    v = apply_pretrained(v, converted["backbone"], (backbone_name,))
    for n in names:
        v = apply_pretrained(v, converted["conv5"], (n,))
    return v["params"], v["frozen"]


# --------------------------------------------------------------------------- CLI


def _count(converted: Mapping[str, Tree]) -> str:
    parts = []
    for part in PARTS:
        for coll in COLLECTIONS:
            n = sum(int(np.size(v)) for v in _flatten(converted[part][coll]).values())
            parts.append(f"{part}/{coll}: {n:,}")
    return ", ".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m mtgrasp_jax.weights", description=__doc__.split("\n")[0]
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("convert", help="torchvision-named ResNet state dict -> backbone .npz")
    c.add_argument("src", help=".pth/.pt (needs torch) or .npz with torchvision key names")
    c.add_argument("--arch", required=True, choices=sorted(ARCHS))
    c.add_argument(
        "--style",
        required=True,
        choices=["caffe", "torchvision"],
        help="caffe: stride on the 1x1, BGR minus mean; torchvision: stride on the 3x3,"
        " RGB/255 with ImageNet mean/std",
    )
    c.add_argument("--out", required=True, help="output .npz")
    i = sub.add_parser("info", help="print the metadata and sizes of a converted file")
    i.add_argument("path")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "convert":
            sd = read_state_dict(args.src)
            conv = convert_state_dict(sd, args.arch, args.style)
            out = save_weights(conv, args.out, arch=args.arch, style=args.style, source=args.src)
            print(f"wrote {out} (arch {args.arch}, style {args.style}; {_count(conv)})")
        else:
            conv, meta = load_backbone_weights(args.path)
            print(", ".join(f"{k}={v}" for k, v in sorted(meta.items())))
            print(_count(conv))
    except WeightsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
