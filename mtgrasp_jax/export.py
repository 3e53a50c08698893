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

Exit status 0, or 2 with one line on stderr for a bad argument (checked before the export
starts: ``--ckpt`` must be a training workdir with a checkpoint, ``--step`` one of its steps,
``--out`` a new folder or an earlier export) or an unreadable workdir.
"""

from __future__ import annotations

import argparse
import gc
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


# -- argument checks shared by the export command lines ----------------------------------------


def checkpoint_steps(workdir) -> list[int]:
    """The steps saved in ``workdir/checkpoints`` (orbax's step folders), sorted."""
    d = Path(workdir) / "checkpoints"
    if not d.is_dir():
        return []
    return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit())


def workdir_problem(workdir, step: int | None = None, flag: str = "--ckpt") -> str | None:
    """Why ``workdir`` (and ``step``) cannot be exported (one line naming the flag), or None."""
    p = Path(workdir)
    if not p.exists():
        return f"{flag} {workdir}: no such folder"
    if not p.is_dir():
        return f"{flag} {workdir}: is a file, not a training workdir"
    if not (p / "config.json").is_file():
        return f"{flag} {workdir}: not a training workdir (no config.json)"
    steps = checkpoint_steps(p)
    if not steps:
        return f"{flag} {workdir}: no checkpoint in {p / 'checkpoints'}"
    if step is not None and step not in steps:
        return (f"--step {step}: no such checkpoint in {p / 'checkpoints'} (steps: "
                f"{', '.join(str(s) for s in steps)})")
    return None


def out_folder_problem(out, replaced_whole: bool = False, flag: str = "--out") -> str | None:
    """Why the folder ``out`` cannot be written (one line), or None. ``replaced_whole``: the
    writer replaces ``out`` whole, so an existing folder must be empty or an earlier export
    (it holds ``metadata.json``)."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        return f"{flag} {out}: is a file, not a folder"
    for parent in p.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                return f"{flag} {out}: {parent} is a file, not a folder"
            break
    if (replaced_whole and p.is_dir() and any(p.iterdir())
            and not (p / "metadata.json").is_file()):
        return (f"{flag} {out}: a folder that is not an earlier export (no metadata.json); the "
                "export replaces it whole, so name a new folder")
    return None


def exit_status(status: int):
    """``sys.exit(status)`` of a command line; after a failure, what third-party threads report
    while the process ends (orbax's abandoned reads of a checkpoint that did not fit, each with
    a traceback) is not printed: the error line said what went wrong."""
    if status:
        from mtgrasp_jax.training.checkpoint import quiet_third_party_errors

        sys.stderr.flush()
        quiet_third_party_errors()
    sys.exit(status)


def run_or_error_line(fn, workdir):
    """``(fn(), None)``, or ``(None, one line)`` when ``fn`` raises ``OSError`` or
    ``ValueError``: the message's first line, naming ``workdir`` when it does not. Orbax's
    abandoned reads of a checkpoint that did not fit, which complain with a traceback when they
    are collected, are collected quietly."""
    hook = sys.unraisablehook
    try:
        return fn(), None
    except (OSError, ValueError) as e:
        # The command exits after this error line; orbax's threads that still run the abandoned
        # reads may raise at any moment until then.
        from mtgrasp_jax.training.checkpoint import quiet_third_party_errors

        quiet_third_party_errors()
        text = (str(e).strip().splitlines() or [type(e).__name__])[0]
        if "stored shape" in text:   # orbax: the arrays do not fit the network of config.json
            text = ("the checkpoint does not fit the network of its config.json "
                    f"({text.split('. ')[0]})")
    try:
        gc.collect()
    finally:
        sys.unraisablehook = hook
    return None, (text if str(workdir) in text else f"--ckpt {workdir}: {text}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mtgrasp_jax.export",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True, help="training workdir")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    ap.add_argument("--platforms", nargs="+", default=None, choices=("cpu", "cuda", "rocm", "tpu"),
                    help="e.g. cpu cuda (default: the current backend)")
    a = ap.parse_args(argv)
    problem = workdir_problem(a.ckpt, a.step) or out_folder_problem(a.out, replaced_whole=True)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    meta, failure = run_or_error_line(
        lambda: export_workdir(a.ckpt, a.out, a.step, a.platforms), a.ckpt)
    if failure is not None:
        print(f"error: {failure}", file=sys.stderr)
        return 2
    size = sum(f.stat().st_size for f in Path(a.out).iterdir()) / 2**20
    print(f"exported {a.ckpt} -> {a.out} ({size:.1f} MiB, {meta['export_seconds']:.1f}s, "
          f"platforms {meta['platforms']})")
    return 0


if __name__ == "__main__":
    exit_status(main())
