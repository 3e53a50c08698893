"""Golden outputs of tiny versions of the shipped configs, to keep refactors bit-exact.

``compute(name, root)`` runs, for ``name`` in ``GOLDEN_CONFIGS`` on the tiny synthetic dataset at
``root``: the parameter tree (paths, shapes, dtypes), the initial parameters, three offline and
two online train steps (every logged metric), ``predict`` on a fixed image with the trained
parameters, and the ONNX graphs of those parameters in onnxruntime on fixed inputs. It returns
a flat dict of NumPy arrays; ``tests/test_golden.py`` compares it with the stored
``tests/golden/<name>.npz``.

Parameters are stored as a SHA-256 of their bytes (bit-exactness) plus their float64 sum and sum
of absolute values (a tolerance check on another kind of CPU, where XLA's code may round the
last bit differently); everything else is stored whole.

Capture (only when a change of the numbers is intended, and say so in the commit):
``python tests/golden/golden.py [NAME ...]`` writes the files (default: both) and the platform
they were made on.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
GOLDEN_CONFIGS = ("tiny_synthetic", "tiny_vmrd")
OFFLINE_STEPS = 3
ONLINE_STEPS = 2


def golden_config(name: str, root):
    """The tiny config ``name``: ``tiny_synthetic`` is the tests' tiny config with the
    synthetic default's learned duplicate suppression on; ``tiny_vmrd`` is ``configs/vmrd.py``'s
    network layout (caffe-style ResNet, frozen BN, conv5 object head and three conv5 relation
    copies) shrunk to the same tiny backbone and canvas, on the same tiny scenes."""
    from tiny_setup import tiny_config, tiny_paper_config

    if name == "tiny_synthetic":
        c = tiny_config(root)
        c.model.dedup.enabled = True
        c.model.dedup.obj_dim = 16
        c.model.dedup.dims = (16,)
        c.model.dedup.score_threshold = 0.0
    elif name == "tiny_vmrd":
        c = tiny_paper_config(root)
    else:
        raise KeyError(name)
    # Every detection and pair of the barely trained nets counts, so that predict's NMS,
    # grasps and relations all run on real values.
    c.model.test.score_threshold = 0.0
    c.model.relation.score_threshold = 0.0
    return c


def platform_fingerprint() -> str:
    """What decides XLA:CPU's rounding: the CPU model and flags, the jax/jaxlib versions and
    the XLA flags (``tests/xla_test_flags.py``)."""
    import jax
    import jaxlib

    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags")):
                cpu += line.split(":", 1)[1].strip() + "|"
                if line.startswith("flags"):
                    break
    except OSError:
        cpu = platform.processor()
    digest = hashlib.sha256(cpu.encode()).hexdigest()[:16]
    xla = " ".join(sorted(os.environ.get("XLA_FLAGS", "").split()))
    return f"jax {jax.__version__} jaxlib {jaxlib.__version__} cpu {digest} xla {xla}"


def _flat(tree, prefix):
    import jax

    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        out[prefix + jax.tree_util.keystr(path)] = np.asarray(leaf)
    return out


def _param_records(tree, tag):
    leaves = _flat(tree, "")
    names = sorted(leaves)
    meta = [f"{n}|{leaves[n].shape}|{leaves[n].dtype}" for n in names]
    sha = [hashlib.sha256(np.ascontiguousarray(leaves[n]).tobytes()).hexdigest() for n in names]
    sums = np.array([[np.sum(leaves[n], dtype=np.float64),
                      np.sum(np.abs(leaves[n]), dtype=np.float64)] for n in names], np.float64)
    return {f"{tag}/tree": np.array(meta), f"{tag}/sha256": np.array(sha), f"{tag}/sums": sums}


def compute(name: str, root) -> dict:
    import jax

    from mtgrasp_jax import onnx_export as ox
    from mtgrasp_jax.data.sources import load_records
    from mtgrasp_jax.inference import make_predict_fn
    from mtgrasp_jax.model.network import build_model
    from mtgrasp_jax.training.loop import make_train_iterator
    from mtgrasp_jax.training.step import (
        init_state,
        make_mesh,
        make_train_step,
        place_state,
        shard_batch,
    )

    cfg = golden_config(name, root)
    model = build_model(cfg)
    state, tx = init_state(cfg, model)
    out = {}
    out.update(_param_records({"params": state.params, "frozen": state.frozen}, "init"))

    mesh = make_mesh(jax.devices()[:1])
    state = place_state(state, mesh)
    it = make_train_iterator(cfg, load_records(cfg, "trainval"))
    metrics = []
    for online, steps in ((False, OFFLINE_STEPS), (True, ONLINE_STEPS)):
        step = make_train_step(cfg, model, tx, mesh, online_relations=online)
        for _ in range(steps):
            state, m = step(state, shard_batch(next(it), mesh))
            metrics.append({k: float(v) for k, v in jax.device_get(m).items()})
    keys = sorted(metrics[0])
    out["train/metric_names"] = np.array(keys)
    out["train/offline"] = np.array([[m[k] for k in keys] for m in metrics[:OFFLINE_STEPS]])
    keys_on = sorted(metrics[-1])
    out["train/online_metric_names"] = np.array(keys_on)
    out["train/online"] = np.array([[m[k] for k in keys_on] for m in metrics[OFFLINE_STEPS:]])
    variables = jax.device_get({"params": state.params, "frozen": state.frozen})
    out.update(_param_records(variables, "trained"))

    hc, wc = cfg.data.canvas
    image = np.random.default_rng(7).uniform(0, 255, (1, hc, wc, 3)).astype(np.float32)
    image_size = np.array([[hc, wc - 8]], np.int32)
    pred = jax.device_get(make_predict_fn(model)(variables, image, image_size))
    for k, v in pred.items():
        out[f"predict/{k}"] = np.asarray(v)

    protos = ox.build_models(model, variables, check=False)
    rng = np.random.default_rng(0)
    for graph, proto in protos.items():
        feeds = ox.random_feeds(model, graph, rng)
        sess = ox.onnxruntime_session(proto)
        names = [o.name for o in sess.get_outputs()]
        for k, v in feeds.items():
            out[f"onnx/{graph}/in/{k}"] = np.asarray(v)
        for k, v in zip(names, sess.run(names, feeds), strict=True):
            out[f"onnx/{graph}/out/{k}"] = np.asarray(v)
    return out


def golden_path(name: str) -> Path:
    return HERE / f"{name}.npz"


def main() -> int:
    import tempfile

    sys.path.insert(0, str(HERE.parent))
    from xla_test_flags import set_test_xla_flags

    set_test_xla_flags()   # the tests' flags: the files are compared under them
    from tiny_setup import tiny_config

    from mtgrasp_jax.data.sources import dataset_root

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "tiny"
        dataset_root(tiny_config(root))
        for name in sys.argv[1:] or GOLDEN_CONFIGS:
            out = compute(name, root)
            out["platform"] = np.array(platform_fingerprint())
            tmp_file = golden_path(name).with_suffix(".tmp.npz")
            np.savez_compressed(tmp_file, **out)
            os.replace(tmp_file, golden_path(name))
            print(f"wrote {golden_path(name)} ({len(out)} arrays)")
    print(json.dumps({"platform": platform_fingerprint()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
