"""Export the jitted inference function with ``jax.export`` for use outside this package.

    python -m mtgrasp_jax.export --ckpt DIR --out PATH

writes the folder PATH (atomically: an existing PATH is replaced whole, and a failed export
leaves it as it was) with:

* ``predict.jaxexport``: the serialized ``jax.export.Exported`` of
  ``predict(weights, images, image_size)`` for the config's fixed canvas at batch 1 (StableHLO,
  for the CPU and, when the jaxlib build allows, CUDA);
* ``weights.npz``: the parameters as a flat list ``w00000, w00001, ...`` (the order the
  exported function takes them);
* ``metadata.json``: what a caller needs: class names, canvas, resize rule (short side, max
  size), input format, thresholds, relation ids and the output layout (names, shapes, dtypes).

The parameters are PASSED IN, not embedded: the artifact stays small and independent of the
weights (re-export is not needed after more training, only a new ``weights.npz``), and large
embedded constants make StableHLO serialisation slow and memory-hungry. The loader
(``mtgrasp_jax.runtime.exported.ExportedModel``) needs ``jax``/``jaxlib`` to run the StableHLO but
imports none of this package's model code.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from mtgrasp_jax.atomic import atomic_path
from mtgrasp_jax.runtime.exported import FORMAT


def export_workdir(workdir, out, step: int | None = None, platforms=None) -> dict:
    """Export the checkpoint of ``workdir`` to the folder ``out``; returns the metadata."""
    from mtgrasp_jax.inference import Predictor
    from mtgrasp_jax.labels import RELATION_NAMES
    from mtgrasp_jax.model.network import MultiTaskNet

    t0 = time.perf_counter()
    predictor = Predictor.from_workdir(workdir, step=step)
    cfg = predictor.config
    model = predictor.model
    leaves, treedef = jax.tree_util.tree_flatten(predictor.variables)

    def predict(weights, images, image_size):
        variables = jax.tree_util.tree_unflatten(treedef, weights)
        return model.apply(variables, images, image_size, method=MultiTaskNet.predict)

    hc, wc = cfg.data.canvas
    specs = ([jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves],
             jax.ShapeDtypeStruct((1, hc, wc, 3), np.float32),
             jax.ShapeDtypeStruct((1, 2), np.int32))
    exported = jax.export.export(jax.jit(predict), platforms=platforms)(*specs)
    blob = exported.serialize()
    out_tree = jax.eval_shape(predict, *specs)
    meta = {
        "format": FORMAT,
        "class_names": list(predictor.class_names),
        "canvas": [hc, wc],
        "short_side": cfg.data.short_side,
        "max_size": cfg.data.max_size,
        "input": "images (1, H, W, 3) float32 RGB in [0, 255], resized by scale = min(short_side"
                 " / min(h, w), max_size / max(h, w), H / h, W / w) and placed top-left in a "
                 "zero canvas; image_size (1, 2) int32 (h, w) of the resized image",
        "backbone_style": cfg.model.backbone.style,
        "thresholds": {"detection_score": cfg.model.test.score_threshold,
                       "nms_iou": cfg.model.test.nms_iou,
                       "relation_score": cfg.model.relation.score_threshold},
        "relation_ids": {name: i for i, name in enumerate(RELATION_NAMES)},
        "outputs": {k: {"shape": list(v.shape), "dtype": str(v.dtype)}
                    for k, v in sorted(out_tree.items())},
        "num_weights": len(leaves),
        "platforms": list(exported.platforms),
        "checkpoint": str(Path(workdir).absolute()),
    }
    with atomic_path(out, directory=True) as tmp:  # the folder is replaced whole, or not at all
        (tmp / "predict.jaxexport").write_bytes(blob)
        np.savez(tmp / "weights.npz",
                 **{f"w{i:05d}": np.asarray(x) for i, x in enumerate(leaves)})
        (tmp / "metadata.json").write_text(json.dumps(meta, indent=2))
    meta["export_seconds"] = time.perf_counter() - t0
    return meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True, help="training workdir")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    ap.add_argument("--platforms", nargs="+", default=None,
                    help="e.g. cpu cuda (default: the current backend)")
    a = ap.parse_args(argv)
    try:
        meta = export_workdir(a.ckpt, a.out, a.step, a.platforms)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    size = sum(f.stat().st_size for f in Path(a.out).iterdir()) / 2**20
    print(f"exported {a.ckpt} -> {a.out} ({size:.1f} MiB, {meta['export_seconds']:.1f}s, "
          f"platforms {meta['platforms']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
