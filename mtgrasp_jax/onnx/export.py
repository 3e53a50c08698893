"""Export a trained network's dense parts to ONNX graphs and their metadata.

    python -m mtgrasp_jax.onnx_export --ckpt DIR --out FOLDER [--step N] [--verify]

(or ``python -m mtgrasp_jax.onnx``) writes the folder FOLDER with ``backbone_rpn.onnx``,
``object_grasp_heads.onnx``, ``relation_head.onnx`` (and ``dedup_head.onnx`` with
``model.dedup``) and ``metadata.json``: the graphs and the host-side steps between them are in
``docs/onnx.md``.

FOLDER is new, or a folder this command wrote before (its ``metadata.json`` of an ONNX format
is the marker, and it holds nothing else than ``.onnx`` graphs of these names), which is then
replaced whole by an atomic swap; a failed export leaves it as it was. Anything else, a
training workdir, a dataset root or a folder with other files (a ``jax.export`` export among
them), is refused before the export starts.

Exit status 0, or 2 with one line on stderr for a bad argument (checked before the export
starts: ``--ckpt`` must be a training workdir with a checkpoint, ``--step`` one of its steps,
``--out`` a new folder or an earlier ONNX export) or an unreadable workdir.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from mtgrasp_jax.onnx.graph import OPSET

FORMAT = "mtgrasp_jax.onnx/2"
#: The graphs an ONNX export may hold (``parts.model_names``), as ``NAME.onnx``.
GRAPH_NAMES = ("backbone_rpn", "object_grasp_heads", "relation_head", "dedup_head")


def onnx_folder_problem(out, flag: str | None = "--out") -> str | None:
    """Why this command may not write the folder ``out`` (one line naming ``flag``), or None:
    the rule of ``atomic.output_folder_problem``, an earlier ONNX export being a folder with a
    ``metadata.json`` of a ``mtgrasp_jax.onnx/`` format and only ``GRAPH_NAMES`` graphs."""
    from mtgrasp_jax.atomic import output_folder_problem
    from mtgrasp_jax.export import metadata_marker_problem

    own = {"metadata.json", *(f"{n}.onnx" for n in GRAPH_NAMES)}
    return output_folder_problem(
        out, lambda p: metadata_marker_problem(
            p, lambda f: isinstance(f, str) and f.startswith("mtgrasp_jax.onnx/"),
            lambda n: n in own, "ONNX export"),
        "ONNX export", flag)


def _io_spec(values) -> dict:
    from onnx import TensorProto

    out = {}
    for v in values:
        t = v.type.tensor_type
        out[v.name] = {"shape": [d.dim_param or d.dim_value for d in t.shape.dim],
                       "dtype": TensorProto.DataType.Name(t.elem_type).lower()}
    return out


def metadata(config, model, protos: dict, class_names) -> dict:
    """``metadata.json``: every parameter the host-side steps of ``docs/onnx.md`` need, and
    each graph's inputs and outputs."""
    from mtgrasp_jax.labels import RELATION_NAMES
    from mtgrasp_jax.layers.resnet import FEATURE_STRIDE

    c = model.cfg
    bb, rel = c.backbone, c.relation
    hc, wc = model.canvas
    return {
        "format": FORMAT,
        "opset": OPSET,
        "class_names": list(class_names),
        "canvas": [hc, wc],
        "short_side": config.data.short_side,
        "max_size": config.data.max_size,
        "input": "image (1, Hc, Wc, 3) float32 RGB in [0, 255]: the image resized (bilinear) "
                 "by scale = min(short_side / min(h, w), max_size / max(h, w), Hc / h, Wc / w) "
                 "and placed top-left in a zero canvas",
        "backbone": {"depth": str(bb.depth), "style": bb.style, "norm": bb.norm},
        "box_convention": c.box_convention,
        "feature_stride": FEATURE_STRIDE,
        "rpn": {"base_size": c.rpn.base_size, "scales": list(c.rpn.scales),
                "ratios": list(c.rpn.ratios), "num_anchors": len(c.rpn.scales) * len(c.rpn.ratios),
                "pre_nms": c.rpn.pre_nms_test, "post_nms": c.rpn.post_nms_test,
                "nms_iou": c.rpn.nms_iou, "min_size": c.rpn.min_size},
        "roi": {"pool_size": c.roi.pool_size, "spatial_scale": 1.0 / FEATURE_STRIDE,
                "pool_mode": c.roi.pool_mode,
                "sampling_ratio": c.roi.sampling_ratio, "aligned": bool(c.roi.aligned),
                "box_stds": list(c.roi.box_stds), "head": c.roi.head},
        "test": {"nms_iou": c.test.nms_iou, "score_threshold": c.test.score_threshold,
                 "max_detections": c.test.max_detections,
                 "refine_boxes": bool(c.test.refine_boxes),
                 "relation_directions": c.test.relation_directions},
        "grasp": {"k": c.grasp.k, "anchor_size": c.grasp.anchor_size, "std": c.grasp.std,
                  "top_n": c.grasp.top_n, "decode": c.grasp.decode},
        "relation": {"max_objects": rel.max_objects, "score_threshold": rel.score_threshold,
                     "pool_mode": rel.pool_mode,
                     "head": rel.head, "box_masks": bool(rel.box_masks),
                     "region_stats": bool(rel.region_stats),
                     # the pixel branch (off at 0): its input crop size s and its layers
                     "pixel_size": int(rel.pixel_size),
                     "pixel_widths": list(rel.pixel_widths),
                     "pixel_embed": rel.pixel_embed,
                     "pixel_dims": list(rel.pixel_dims),
                     "pixel_roi_align": {"spatial_scale": 1.0, "sampling_ratio": 2,
                                         "aligned": True}},
        "dedup": _dedup_metadata(c),
        "relation_ids": {name: i for i, name in enumerate(RELATION_NAMES)},
        "models": {name: {"file": f"{name}.onnx", "inputs": _io_spec(p.graph.input),
                          "outputs": _io_spec(p.graph.output)}
                   for name, p in protos.items()},
    }


def _dedup_metadata(c) -> dict:
    """``metadata.json`` ``dedup``: off, or what the dedup step of the recipe needs."""
    from mtgrasp_jax.perception.dedup import NUM_GEOMETRY

    dd = c.dedup
    if not dd.enabled:
        return {"enabled": False}
    return {"enabled": True, "max_detections": int(dd.max_detections),
            "score_threshold": float(dd.score_threshold), "num_geometry": NUM_GEOMETRY}


def export_onnx(config, model, variables, out, extra: dict | None = None,
                class_names=None, verify: bool = False) -> dict:
    """Build, check and write the graphs (``parts.model_names``) and ``metadata.json`` as the
    folder ``out``: new or an earlier ONNX export (:func:`onnx_folder_problem`, ``ValueError``
    with its line before anything is built), replaced whole at the end, or not at all.

    ``verify``: first run onnxruntime against JAX on random inputs
    (``verify.compare_with_onnxruntime``) and store the differences in the metadata under
    ``max_relative_difference``. Returns the metadata.
    """
    from mtgrasp_jax.atomic import atomic_output_folder
    from mtgrasp_jax.data.sources import class_list
    from mtgrasp_jax.onnx.parts import build_models
    from mtgrasp_jax.onnx.verify import compare_with_onnxruntime

    problem = onnx_folder_problem(out, flag=None)
    if problem is not None:
        raise ValueError(problem)
    protos = build_models(model, variables)
    meta = metadata(config, model, protos, class_names or class_list(config))
    meta.update(extra or {})
    if verify:
        meta["max_relative_difference"] = compare_with_onnxruntime(model, variables, protos)
    text = json.dumps(meta, indent=2, allow_nan=False) + "\n"
    with atomic_output_folder(out, lambda: onnx_folder_problem(out, flag=None)) as tmp:
        for name, proto in protos.items():
            (tmp / f"{name}.onnx").write_bytes(proto.SerializeToString())
        (tmp / "metadata.json").write_text(text, encoding="utf-8")
    return meta


def export_workdir(workdir, out, step: int | None = None, verify: bool = False) -> dict:
    """Export the (latest or given) checkpoint of a training workdir to folder ``out``."""
    from mtgrasp_jax.inference import Predictor

    problem = onnx_folder_problem(out, flag=None)
    if problem is not None:
        raise ValueError(problem)
    t0 = time.perf_counter()
    p = Predictor.from_workdir(workdir, step=step)
    meta = export_onnx(p.config, p.model, p.variables, out,
                       extra={"checkpoint": str(Path(workdir).absolute()),
                              "step": "latest" if step is None else int(step)},
                       class_names=p.class_names, verify=verify)
    meta["export_seconds"] = time.perf_counter() - t0
    return meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mtgrasp_jax.onnx_export",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True, help="training workdir")
    ap.add_argument("--out", required=True,
                    help="output folder: a new one, or an earlier ONNX export, replaced whole")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    ap.add_argument("--verify", action="store_true",
                    help="also run onnxruntime against JAX on random inputs; the max relative "
                         "differences are printed and stored in metadata.json")
    a = ap.parse_args(argv)
    from mtgrasp_jax.export import run_or_error_line, workdir_problem

    problem = workdir_problem(a.ckpt, a.step) or onnx_folder_problem(a.out)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    meta, failure = run_or_error_line(
        lambda: export_workdir(a.ckpt, a.out, a.step, verify=a.verify), a.ckpt)
    if failure is not None:
        print(f"error: {failure}", file=sys.stderr)
        return 2
    size = sum((Path(a.out) / f"{n}.onnx").stat().st_size for n in meta["models"]) / 2**20
    print(f"exported {a.ckpt} -> {a.out} ({size:.1f} MiB, {meta['export_seconds']:.1f}s, "
          f"opset {OPSET})")
    for name, diffs in meta.get("max_relative_difference", {}).items():
        print(f"  {name}: " + ", ".join(f"{k} {v:.2e}" for k, v in diffs.items()))
    return 0
