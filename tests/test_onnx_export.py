"""The ONNX graphs built from the Flax variables give the JAX outputs in onnxruntime.

Random weights (every leaf drawn at random: He-scaled kernels, non-trivial FrozenBN statistics
and GroupNorm affines, non-zero biases) on the tree of ``init_state``; both norms, both styles,
basic and bottleneck blocks, a non-square canvas; the heads are also checked against the
network's own composition (``object_outputs`` / ``relation_outputs`` on real RoIAlign outputs);
the CLI on the trained tiny workdir, with a real image of the synthetic dataset.

Tolerance: max |onnx - jax| / max |jax| < TOL per output (measured: a few 1e-6 at most).
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import pytest
from tiny_setup import tiny_config

from mtgrasp_jax import onnx_export as ox
from mtgrasp_jax.geometry.boxes import union_box
from mtgrasp_jax.model.network import ordered_pairs
from mtgrasp_jax.model.resnet import max_pool_3x3_s2
from mtgrasp_jax.training.step import build_model, init_state

TOL = 1e-4
MAX_SEEN: dict[str, float] = {}


def _record(tag, diffs: dict):
    for k, v in diffs.items():
        MAX_SEEN[f"{tag}/{k}"] = v
        assert v < TOL, f"{tag}: {k} differs by {v:.2e} (relative to its scale)"


def _random_variables(config, model, seed=0):
    """init_state's variable tree with every leaf random (so that folding errors show)."""
    ref = jax.eval_shape(lambda: init_state(config, model)[0])
    rng = np.random.default_rng(seed)

    def fill(path, x):
        name, s = jax.tree_util.keystr(path), x.shape
        if name.endswith("['kernel']"):
            return rng.normal(0, np.sqrt(2.0 / np.prod(s[:-1])), s).astype(np.float32)
        if name.endswith("['var']"):
            return rng.uniform(0.3, 3.0, s).astype(np.float32)
        if name.endswith("['scale']"):
            return rng.uniform(0.5, 1.5, s).astype(np.float32)
        if name.endswith("['mean']"):
            return rng.normal(0, 0.5, s).astype(np.float32)
        return rng.normal(0, 0.1, s).astype(np.float32)  # biases

    return jax.tree_util.tree_map_with_path(fill, {"params": ref.params, "frozen": ref.frozen})


VARIANTS = {
    # (norm, style, depth, canvas)
    "group-torchvision-basic": ("group", "torchvision", "tiny", (96, 96)),
    "frozen_bn-caffe-bottleneck": ("frozen_bn", "caffe", "50", (96, 112)),
    "group-torchvision-bottleneck": ("group", "torchvision", "50", (64, 80)),
    "frozen_bn-torchvision-basic": ("frozen_bn", "torchvision", "tiny", (80, 64)),
}


@pytest.fixture(scope="module", params=list(VARIANTS))
def variant(request, tmp_path_factory):
    norm, style, depth, canvas = VARIANTS[request.param]
    c = tiny_config(tmp_path_factory.mktemp("unused"))
    b = c.model.backbone
    b.norm, b.style, b.depth = norm, style, depth
    b.stage_sizes, b.base_width, b.conv5_blocks = (1, 1, 1), 8, 1
    c.data.canvas = canvas
    model = build_model(c)
    variables = _random_variables(c, model, seed=len(request.param))
    if norm == "frozen_bn":
        assert jax.tree_util.tree_leaves(variables["frozen"])
    protos = ox.build_models(model, variables)  # onnx.checker(full_check=True) inside
    return request.param, c, model, variables, protos


def test_graphs_match_jax_on_random_inputs(variant):
    tag, _, model, variables, protos = variant
    diffs = ox.compare_with_onnxruntime(model, variables, protos, seed=1)
    assert set(diffs) == set(ox.MODEL_NAMES)
    for name, d in diffs.items():
        _record(f"{tag}/{name}", d)

    # the batch dimension of backbone_rpn is dynamic: two images at once = one at a time
    sess = ox.onnxruntime_session(protos["backbone_rpn"])
    rng = np.random.default_rng(5)
    images = rng.uniform(0, 255, (2, *model.canvas, 3)).astype(np.float32)
    both = sess.run(None, {"image": images})
    second = sess.run(None, {"image": images[1:]})
    for a, b in zip(both, second, strict=True):
        assert a.shape[0] == 2
        assert ox.max_relative_difference(a[1:], b) < 1e-6


def test_heads_match_the_network_composition(variant):
    """Pooled features from the network's own RoIAlign; dynamic R; relation pairs gathered."""
    tag, _, model, variables, protos = variant
    rng = np.random.default_rng(2)
    hc, wc = model.canvas
    image = rng.uniform(0, 255, (1, hc, wc, 3)).astype(np.float32)
    xy = rng.uniform(0, [wc * 0.6, hc * 0.6], (1, 5, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(8, 40, (1, 5, 2))], -1).astype(np.float32)

    def net(m, image, boxes):
        feats = m.extract(image)
        pooled, logits, deltas = m.object_outputs(feats, boxes)
        g_deltas, g_logits = m.grasp_outputs(pooled)
        d = boxes.shape[1]
        rel, _ = m.relation_outputs(feats, boxes, jnp.ones((1, d), bool))
        pi, pj = ordered_pairs(d)
        unions = m.pool(feats, union_box(boxes[:, pi], boxes[:, pj], xp=jnp))
        return pooled[0], logits[0], deltas[0], g_deltas[0], g_logits[0], rel[0], unions

    pooled, logits, deltas, g_deltas, g_logits, rel, unions = jax.device_get(
        jax.jit(lambda v, i, b: model.apply(v, i, b, method=net))(variables, image, boxes))

    heads = ox.onnxruntime_session(protos["object_grasp_heads"])
    names = [o.name for o in heads.get_outputs()]
    want = dict(cls_logits=logits, box_deltas=deltas, grasp_deltas=g_deltas,
                grasp_logits=g_logits)
    for r in (5, 1):  # the same session at two values of the dynamic R
        got = dict(zip(names, heads.run(names, {"pooled": np.asarray(pooled[:r])}), strict=True))
        _record(f"{tag}/composition/heads_R{r}",
                {k: ox.max_relative_difference(got[k], want[k][:r]) for k in names})

    first, second = ordered_pairs(5)
    relation = ox.onnxruntime_session(protos["relation_head"])
    (got,) = relation.run(None, {"pooled_objects": np.asarray(pooled),
                                 "pooled_unions": np.asarray(unions),
                                 "first": first.astype(np.int64),
                                 "second": second.astype(np.int64)})
    assert got.shape == rel.shape == (20, 3)
    _record(f"{tag}/composition/relation",
            {"relation_logits": ox.max_relative_difference(got, rel)})


def test_norm_parameters_reach_the_graph(variant):
    """Perturbing a FrozenBN statistic (or a GroupNorm scale) must change the ONNX output."""
    tag, config, model, variables, _ = variant
    v = jax.tree_util.tree_map(np.array, variables)
    if config.model.backbone.norm == "frozen_bn":
        v["frozen"]["backbone"]["stem"]["bn1"]["mean"] += 1.0
    else:
        v["params"]["backbone"]["stem"]["bn1"]["gn"]["scale"] *= 2.0
    a = ox.onnxruntime_session(ox.build_backbone_rpn(model, variables))
    b = ox.onnxruntime_session(ox.build_backbone_rpn(model, v))
    feeds = ox.random_feeds(model, "backbone_rpn", np.random.default_rng(3))
    fa, fb = a.run(["features"], feeds)[0], b.run(["features"], feeds)[0]
    assert ox.max_relative_difference(fb, fa) > 1e-3, tag


@pytest.mark.parametrize("mode", ["pytorch", "caffe"])
@pytest.mark.parametrize("hw", [(9, 12), (10, 7), (2, 3)])
def test_max_pool_pad_inf_matches_jax(mode, hw):
    x = np.random.default_rng(4).normal(0, 1, (2, *hw, 3)).astype(np.float32)
    g = ox._Graph("pool")
    y = ox._max_pool_3x3_s2(g, ox._nhwc_to_nchw(g, "x", "nchw"), hw[0], hw[1], mode, "pool")
    out = ox._nchw_to_nhwc(g, y, "y")
    want = np.asarray(max_pool_3x3_s2(jnp.asarray(x), mode))
    proto = g.model([ox._value_info("x", x.shape)], [ox._value_info(out, want.shape)])
    onnx.checker.check_model(proto, full_check=True)
    (got,) = ox.onnxruntime_session(proto).run(None, {"x": x})
    np.testing.assert_array_equal(got, want)


def test_cli_exports_a_trained_workdir(tiny_workdir, tiny_root, tmp_path, capsys):
    from mtgrasp_jax.inference import Predictor, load_image

    out = tmp_path / "onnx"
    assert ox.main(["--ckpt", str(tiny_workdir), "--out", str(out), "--verify"]) == 0
    assert "exported" in capsys.readouterr().out
    files = sorted(p.name for p in out.iterdir())
    assert files == sorted([f"{n}.onnx" for n in ox.MODEL_NAMES] + ["metadata.json"])
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["format"] == ox.FORMAT and meta["opset"] == ox.OPSET
    assert meta["canvas"] == [96, 96] and meta["class_names"][0] == "__background__"
    assert meta["backbone"]["norm"] == "group" and meta["roi"]["spatial_scale"] == 1 / 16
    assert meta["models"]["backbone_rpn"]["inputs"]["image"]["shape"] == ["N", 96, 96, 3]
    assert meta["models"]["object_grasp_heads"]["outputs"]["grasp_deltas"]["shape"] == [
        "R", 7 * 7 * 4, 5]
    assert set(meta["models"]["relation_head"]["inputs"]) == {
        "pooled_objects", "pooled_unions", "first", "second"}
    for name, d in meta["max_relative_difference"].items():
        _record(f"cli/{name}", d)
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
    _record("cli/real_image", {k: ox.max_relative_difference(got[k], want[k]) for k in names})


def test_report_largest_differences():
    """Runs last in this module: prints the largest relative difference seen (pytest -s)."""
    if not MAX_SEEN:
        pytest.skip("no comparisons ran")
    worst = max(MAX_SEEN, key=MAX_SEEN.get)
    print(f"\nONNX vs JAX: {len(MAX_SEEN)} outputs compared, largest relative difference "
          f"{MAX_SEEN[worst]:.2e} ({worst})")
    for group in sorted({k.split("/")[0] for k in MAX_SEEN}):
        v = max(x for k, x in MAX_SEEN.items() if k.split("/")[0] == group)
        print(f"  {group}: {v:.2e}")
    assert MAX_SEEN[worst] < TOL

