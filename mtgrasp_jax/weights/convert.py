"""torchvision-named ResNet state dicts -> Flax variables of the backbone and conv5 head.

SRC is a PyTorch state dict (``.pth`` / ``.pt``, needs torch: ``pip install torch==2.13.0`` or the
``[torch]`` extra) or an ``.npz`` holding the same keys (``conv1.weight``, ``bn1.weight``,
``bn1.bias``, ``bn1.running_mean``, ``bn1.running_var``, ``layer1.0.conv1.weight``, ...,
``layer1.0.downsample.0.weight``, ``layer1.0.downsample.1.*``, ``layer4.*``, ``fc.*``).
torchvision's ``resnet101-*.pth`` and the caffe-style ``resnet101_caffe.pth`` used by
Faster R-CNN code share these names; they differ in where the stride sits and in the input
normalisation, which is why the style must be given and is stored with the weights.

Mapping (torch -> Flax; see :mod:`mtgrasp_jax.layers.resnet` for the module layout):

* ``conv1``/``bn1`` -> ``stem/conv1``, ``stem/bn1``;
* ``layer{k}.{j}.conv{n}`` / ``bn{n}`` -> ``layer{k}/block_{j}/conv{n}`` / ``bn{n}``;
* ``layer{k}.{j}.downsample.0`` / ``.1`` -> ``layer{k}/block_{j}/downsample_conv`` / ``_bn``;
* conv ``weight`` (O, I, kh, kw) -> ``kernel`` (kh, kw, I, O) in collection ``params``;
* BN ``weight, bias, running_mean, running_var`` -> ``scale, bias, mean, var`` in ``frozen``;
* layer1..layer3 form the ``backbone`` part, layer4 the ``conv5`` part (to initialise the object
  head and the relation branches); ``fc.*`` and ``*.num_batches_tracked`` are ignored.
* A file whose BatchNorms carry no running statistics at all (affine only) gets mean 0 and
  var 1 - eps, so that the frozen BN is exactly ``x * scale + bias``.
"""

from __future__ import annotations

import os
import re
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mtgrasp_jax.weights.layout import (
    PARTS,
    Tree,
    WeightsError,
    flatten_tree,
    key_lists,
    model_shapes,
    unflatten_tree,
    value_problems,
)

_BN_TORCH = {"scale": "weight", "bias": "bias", "mean": "running_mean", "var": "running_var"}
_STATS = ("mean", "var")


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
            for path, shape in flatten_tree(tree).items():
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


def convert_state_dict(state_dict: Mapping[str, Any], arch: str, style: str, *,
                       source: str = "the state dict") -> dict[str, Tree]:
    """torchvision-named ResNet state dict -> Flax variables of the backbone and conv5 head.

    Args:
      state_dict: key -> array-like (numpy arrays; anything ``np.asarray`` accepts).
      arch: 'resnet101' | 'resnet50' | 'resnet18'.
      style: 'caffe' | 'torchvision' (not visible in the weights; must match the config).
      source: what the messages call the state dict (the file's path).

    Returns:
      ``{'backbone': {'params': ..., 'frozen': ...}, 'conv5': {'params': ..., 'frozen': ...}}``,
      nested dicts of float32 numpy arrays laid out exactly like ``ResNetC4(...).init(...)`` and
      ``ResNetConv5Head(...).init(...)``.

    Raises:
      WeightsError, one line naming ``source``: the counts of missing, unexpected and
      mis-shaped keys with the first three of each (:func:`.layout.key_lists`) and a guess of
      the file's arch, and the keys with bad values (arrays that are not floating point,
      non-finite values, negative BatchNorm running variances: :func:`.layout.value_problems`).
    """
    from mtgrasp_jax.layers.image import STYLES
    from mtgrasp_jax.layers.resnet import BN_EPS

    if style not in STYLES:
        raise WeightsError(f"unknown style {style!r}; expected one of {STYLES}")
    expected = expected_torch_keys(arch)
    sd = _strip_prefix(state_dict)
    affine_only = not any(k.endswith((".running_mean", ".running_var")) for k in sd)

    missing, shapes, present = [], [], []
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
        present.append((key, arr))
        if arr.dtype.kind != "f":
            continue   # named by value_problems below
        arr = arr.astype(np.float32)
        if coll == "params":
            arr = np.transpose(arr, (2, 3, 1, 0))  # OIHW -> HWIO
        flat[part][(coll,) + path] = np.ascontiguousarray(arr)
    unexpected = sorted(k for k in sd if k not in expected and not _is_ignored(k))
    order = {k: i for i, k in enumerate(sd)}   # name the keys in the file's order
    values = value_problems(sorted(present, key=lambda kv: order[kv[0]]))

    if missing or shapes or unexpected:
        raise WeightsError(
            f"{source} does not fit arch={arch}: {len(missing)} missing, "
            f"{len(unexpected)} unexpected, {len(shapes)} mis-shaped keys"
            + "".join(f"; {v}" for v in values) + f"; {_guess_arch(list(sd))}; "
            + key_lists(("missing", missing), ("unexpected", unexpected),
                        ("wrong shape", shapes)))
    if values:
        raise WeightsError(f"{source}: " + "; ".join(values))
    return {p: unflatten_tree(flat[p]) for p in PARTS}


_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")   # a zip archive (np.savez), an empty one
_NPY_MAGIC = b"\x93NUMPY"


def file_kind(path: str | os.PathLike) -> str:
    """What a file that NumPy cannot read as expected is, from its first bytes (a phrase:
    'an empty file (0 bytes)', 'a text file (it begins "1 2 3")', 'a zip archive (an .npz?)',
    'a pickle', 'a .npy array', or 'not a NumPy file (its first bytes are ...)')."""
    with open(path, "rb") as f:
        head = f.read(64)
    if not head:
        return "an empty file (0 bytes)"
    if head.startswith(_NPY_MAGIC):
        return "a .npy array"
    if head.startswith(_ZIP_MAGIC):
        return "a zip archive (an .npz?)"
    if head[:1] == b"\x80":
        return "a pickle"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is not None and all(c.isprintable() or c in "\t\r\n" for c in text):
        first = text.strip().splitlines()[0][:30] if text.strip() else ""
        return f"a text file (it begins {first!r})"
    return f"not a NumPy file (its first bytes are {head[:8]!r})"


def _read_npz(path: str) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` state dict; WeightsError (one line) for anything else."""
    kind = file_kind(path)
    if kind != "a zip archive (an .npz?)":
        raise WeightsError(f"{path}: {kind}, not an .npz state dict (np.savez of the tensors)")
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except ValueError as e:
        if "pickle" in str(e):
            raise WeightsError(f"{path}: holds object (pickled) arrays, not numeric ones; save "
                               "the tensors as arrays (v.numpy())") from None
        raise WeightsError(f"{path}: not a readable .npz ({_first_line(e)})") from None
    except (OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise WeightsError(f"{path}: not a readable .npz ({_first_line(e)})") from None
    if not out:
        raise WeightsError(f"{path}: an .npz without any array (an empty state dict)")
    return out


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a ``.npz`` (torch key names) or a PyTorch ``.pth``/``.pt``/``.bin`` state dict.

    WeightsError (one line naming the file) for a missing, empty, unreadable or empty-of-arrays
    file."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise WeightsError(f"{path}: is a folder, not a weights file")
    if not os.path.isfile(path):
        raise WeightsError(f"no such file: {path}")
    if path.endswith(".npz"):
        return _read_npz(path)
    if not path.endswith((".pth", ".pt", ".bin", ".pkl")):
        raise WeightsError(f"{path}: expected a .pth/.pt (PyTorch) or .npz state dict")
    if os.path.getsize(path) == 0:
        raise WeightsError(f"{path}: an empty file (0 bytes), not a PyTorch state dict")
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
        raise WeightsError(f"{path}: torch.load failed ({_first_line(e)}); expected a plain "
                           "state dict") from None
    for k in ("state_dict", "model", "model_state_dict"):
        if isinstance(obj, Mapping) and isinstance(obj.get(k), Mapping):
            obj = obj[k]
            break
    if not isinstance(obj, Mapping):
        raise WeightsError(f"{path}: expected a state dict (mapping), found {type(obj).__name__}")
    if not obj:
        raise WeightsError(f"{path}: an empty state dict (no tensors)")
    out = {}
    for k, v in obj.items():
        if hasattr(v, "detach"):
            v = v.detach().cpu()
            v = v.float().numpy() if v.is_floating_point() else v.numpy()
        out[str(k)] = v if isinstance(v, np.ndarray) else _as_array(v)
    return out


def _as_array(v) -> np.ndarray:
    """A state dict's non-tensor entry as an array (0-d object for what NumPy cannot take)."""
    try:
        return np.asarray(v)
    except ValueError:
        out = np.empty((), dtype=object)
        out[()] = v
        return out
