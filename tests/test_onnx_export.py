"""``python -m mtgrasp_jax.onnx_export`` on the trained tiny workdir (the synthetic config's
heads: mlp object and relation heads, box masks, the pixel branch, region statistics, refined
boxes): the folder's files and metadata, ``--verify``'s differences, and the backbone graph on
a real image of the synthetic dataset; both module entry points of the command."""

import json
import subprocess
import sys

import jax
import numpy as np
import onnx

from mtgrasp_jax import onnx_export as ox

TOL = 1e-4


def test_cli_exports_a_trained_workdir(tiny_workdir, tiny_root, tmp_path, capsys):
    from mtgrasp_jax.inference import Predictor, load_image
    from mtgrasp_jax.train_state.checkpoint import load_config

    out = tmp_path / "onnx"
    assert ox.main(["--ckpt", str(tiny_workdir), "--out", str(out), "--verify"]) == 0
    printed = capsys.readouterr().out
    assert "exported" in printed and "relation_logits" in printed
    files = sorted(p.name for p in out.iterdir())  # no temporary left behind
    assert files == sorted([f"{n}.onnx" for n in ox.MODEL_NAMES] + ["metadata.json"])
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["format"] == ox.FORMAT == "mtgrasp_jax.onnx/2" and meta["opset"] == ox.OPSET
    assert meta["canvas"] == [96, 96] and meta["class_names"][0] == "__background__"
    assert meta["backbone"]["norm"] == "group" and meta["roi"]["spatial_scale"] == 1 / 16
    assert meta["models"]["backbone_rpn"]["inputs"]["image"]["shape"] == ["N", 96, 96, 3]
    assert meta["models"]["object_grasp_heads"]["outputs"]["grasp_deltas"]["shape"] == [
        "R", 7 * 7 * 4, 5]
    assert meta["step"] == "latest" and meta["checkpoint"] == str(tiny_workdir.absolute())
    # the sections hold what docs/onnx.md's recipe reads, no more
    assert set(meta["roi"]) == {"pool_size", "spatial_scale", "pool_mode", "sampling_ratio",
                                "aligned", "box_stds", "head"}
    assert meta["roi"]["pool_mode"] == "align"
    assert set(meta["test"]) == {"nms_iou", "score_threshold", "max_detections",
                                 "refine_boxes", "relation_directions"}
    assert meta["test"]["relation_directions"] == "averaged"
    assert meta["grasp"]["decode"] == "trained"
    assert meta["box_convention"] == "continuous" and meta["relation"]["pool_mode"] == "roi"
    assert set(meta["relation"]) == {"max_objects", "score_threshold", "pool_mode", "head",
                                     "box_masks",
                                     "region_stats", "pixel_size", "pixel_widths",
                                     "pixel_embed", "pixel_dims", "pixel_roi_align"}
    # the synthetic config's heads and test options, as the workdir's config has them
    cfg = load_config(tiny_workdir).model
    s = cfg.relation.pixel_size
    assert s > 0 and cfg.relation.box_masks and cfg.relation.region_stats
    rel = meta["relation"]
    assert (rel["head"], rel["box_masks"], rel["region_stats"], rel["pixel_size"]) == (
        "mlp", True, True, s)
    assert rel["pixel_roi_align"] == {"spatial_scale": 1.0, "sampling_ratio": 2,
                                      "aligned": True}
    assert (meta["roi"]["head"], meta["test"]["refine_boxes"]) == ("mlp", cfg.test.refine_boxes)
    assert meta["dedup"] == {"enabled": False}  # the tiny config turns it off
    inputs = meta["models"]["relation_head"]["inputs"]
    assert list(inputs) == ["pooled_objects", "pooled_unions", "first", "second",
                            "union_masks", "pair_pixels"]
    assert inputs["pair_pixels"]["shape"] == ["P", s, s, 5]
    assert set(meta["max_relative_difference"]) == set(ox.MODEL_NAMES)
    for name, d in meta["max_relative_difference"].items():
        assert d and all(v < TOL for v in d.values()), (name, d)
    for name in ox.MODEL_NAMES:
        onnx.checker.check_model(str(out / f"{name}.onnx"), full_check=True)

    # a real image of the synthetic dataset, prepared as the Predictor does
    p = Predictor.from_workdir(tiny_workdir)
    image = load_image(sorted((tiny_root / "JPEGImages").glob("*.jpg"))[0])
    canvas, _, _ = p.prepare(image)
    feeds = {"image": canvas[None].astype(np.float32)}
    sess = ox.onnxruntime_session(onnx.load(str(out / "backbone_rpn.onnx")))
    names = [o.name for o in sess.get_outputs()]
    got = dict(zip(names, sess.run(names, feeds), strict=True))
    want = ox.jax_reference(p.model, p.variables, "backbone_rpn", feeds)
    ref = jax.device_get(jax.jit(lambda v, x: p.model.apply(
        v, x, method=lambda m, x: m.rpn(m.extract(x))))(p.variables, feeds["image"]))
    np.testing.assert_array_equal(want["rpn_logits"], np.asarray(ref[0]))
    for k in names:
        assert ox.max_relative_difference(got[k], want[k]) < TOL, k


def test_cli_reports_a_missing_workdir(tmp_path, capsys):
    assert ox.main(["--ckpt", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert not (tmp_path / "o").exists()


def test_both_module_commands_run():
    for module in ("mtgrasp_jax.onnx_export", "mtgrasp_jax.onnx"):
        r = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, (module, r.stderr)
        assert "--ckpt" in r.stdout and "--verify" in r.stdout and not r.stderr, module
