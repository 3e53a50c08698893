"""The ONNX graphs built from the Flax variables give the JAX outputs in onnxruntime.

Random weights (every leaf drawn at random: He-scaled kernels, non-trivial FrozenBN statistics
and GroupNorm affines, non-zero biases) on the tree of ``init_state``; both norms, both styles,
basic and bottleneck blocks, a non-square canvas, both RoI / relation head kinds (conv5, mlp)
and the relation box masks (the MLP's extra channels and the conv5 path's 1x1 conv) and pixel
branch (``relation.pixel_size > 0``, with MLP and conv5 relation branches, with and without box
masks, torchvision and caffe input normalisation, on the canvas or on the stem's features,
``relation.pixel_source``) and the region statistics
(``relation.region_stats``, with and without box masks); the heads are also checked against the
network's own composition (``object_outputs`` / ``relation_outputs`` on real RoIAlign outputs,
box masks and pixel crops computed by NumPy (JAX for the RoIAlign) as the module docstring's
recipe says); the CLI on the trained tiny workdir (the synthetic config's heads: MLP, box
masks, pixel branch), with a real image of the synthetic dataset.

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
from mtgrasp_jax.geometry.boxes import box_coverage_grid, scale_about_centre, union_box
from mtgrasp_jax.model.network import ordered_pairs
from mtgrasp_jax.model.resnet import max_pool_3x3_s2, normalise_image
from mtgrasp_jax.ops.roi_align import roi_align, roi_align_per_image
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


MLP_HEADS = dict(roi_head="mlp", roi_mlp_dims=(24, 16), rel_head="mlp", rel_mlp_dims=(20,))
PIXELS = dict(pixel_size=8, pixel_widths=(4,), pixel_embed=3, pixel_dims=(6,))
REGION = dict(region_stats=True, region_embed=4, region_dims=(5,))
VARIANTS = {
    # (norm, style, depth, canvas, head settings (default: conv5 heads, no box masks, no pixel
    # branch; the synthetic config the tests start from has MLP heads, box masks and pixels))
    "group-torchvision-basic": ("group", "torchvision", "tiny", (96, 96), {}),
    "frozen_bn-caffe-bottleneck": ("frozen_bn", "caffe", "50", (96, 112), {}),
    "group-torchvision-bottleneck": ("group", "torchvision", "50", (64, 80), {}),
    "frozen_bn-torchvision-basic": ("frozen_bn", "torchvision", "tiny", (80, 64), {}),
    "mlp-heads-box_masks-pixels-region-context": (
        "group", "torchvision", "tiny", (96, 80),
        dict(MLP_HEADS, box_masks=True, context_scale=1.7, gated_regions=True, **PIXELS,
             **REGION, roi_pixel_size=14, roi_pixel_widths=(4, 6))),
    "conv5-box_masks": ("frozen_bn", "torchvision", "tiny", (80, 96), dict(box_masks=True)),
    "conv5-caffe-pixels": ("frozen_bn", "caffe", "tiny", (64, 96), dict(PIXELS)),
    "conv5-region": ("group", "torchvision", "tiny", (80, 80), dict(REGION)),
    "mlp-heads-box_masks-stem-pixels-region": (
        "group", "torchvision", "tiny", (80, 96),
        dict(MLP_HEADS, box_masks=True, **dict(PIXELS, pixel_widths=()), pixel_source="stem",
             **REGION)),
    "stride8-mlp-heads": ("group", "torchvision", "tiny", (96, 80),
                          dict(MLP_HEADS, feature_stride=8)),
}


@pytest.fixture(scope="module", params=list(VARIANTS))
def variant(request, tmp_path_factory):
    norm, style, depth, canvas, heads = VARIANTS[request.param]
    c = tiny_config(tmp_path_factory.mktemp("unused"))
    b = c.model.backbone
    b.norm, b.style, b.depth = norm, style, depth
    b.stage_sizes, b.base_width, b.conv5_blocks = (1, 1, 1), 8, 1
    b.feature_stride = heads.get("feature_stride", 16)
    c.data.canvas = canvas
    roi, rel = c.model.roi, c.model.relation
    roi.head = heads.get("roi_head", "conv5")
    roi.mlp_dims = heads.get("roi_mlp_dims", roi.mlp_dims)
    roi.context_scale = heads.get("context_scale", 0.0)  # explicit: the synthetic config's 2
    roi.pixel_size = heads.get("roi_pixel_size", 0)
    roi.pixel_widths = heads.get("roi_pixel_widths", roi.pixel_widths)
    rel.head = heads.get("rel_head", "conv5")
    rel.mlp_dims = heads.get("rel_mlp_dims", rel.mlp_dims)
    rel.box_masks = heads.get("box_masks", False)
    rel.pixel_size = heads.get("pixel_size", 0)  # explicit: the synthetic config has 32
    rel.region_stats = heads.get("region_stats", False)
    rel.gated_regions = heads.get("gated_regions", False)
    rel.pixel_source = heads.get("pixel_source", "image")
    for k in ("pixel_widths", "pixel_embed", "pixel_dims", "region_embed", "region_dims"):
        setattr(rel, k, heads.get(k, getattr(rel, k)))
    model = build_model(c)
    variables = _random_variables(c, model, seed=len(request.param))
    assert ("rel_pixels" in variables["params"]) == (rel.pixel_size > 0)
    assert ("rel_region" in variables["params"]) == rel.region_stats
    if norm == "frozen_bn":
        assert jax.tree_util.tree_leaves(variables["frozen"])
    protos = ox.build_models(model, variables)  # onnx.checker(full_check=True) inside
    return request.param, c, model, variables, protos


def test_graphs_match_jax_on_random_inputs(variant):
    tag, config, model, variables, protos = variant
    diffs = ox.compare_with_onnxruntime(model, variables, protos, seed=1)
    assert set(diffs) == set(ox.MODEL_NAMES)
    for name, d in diffs.items():
        _record(f"{tag}/{name}", d)

    # the exported head kinds: the graph's inputs and the metadata follow the config
    rel = config.model.relation
    inputs = [i.name for i in protos["relation_head"].graph.input]
    assert inputs == list(ox.relation_input_names(model))
    assert ("union_masks" in inputs) == (rel.box_masks or rel.region_stats)
    assert ("pair_pixels" in inputs) == (rel.pixel_size > 0)
    meta = ox.metadata(config, model, protos, [f"c{i}" for i in range(model.num_classes)])
    assert meta["roi"]["head"] == config.model.roi.head
    assert meta["roi"]["context_scale"] == config.model.roi.context_scale
    stride = config.model.backbone.feature_stride
    assert meta["feature_stride"] == stride and meta["roi"]["spatial_scale"] == 1 / stride
    hc, wc = model.canvas
    assert meta["models"]["backbone_rpn"]["outputs"]["features"]["shape"][1:3] == [
        hc // stride, wc // stride]
    heads_inputs = [i.name for i in protos["object_grasp_heads"].graph.input]
    assert heads_inputs == (["pooled"] + (["pooled_context"] if config.model.roi.context_scale
                                          else [])
                            + (["roi_pixels"] if config.model.roi.pixel_size else []))
    assert meta["roi"]["pixel_size"] == config.model.roi.pixel_size
    if config.model.roi.pixel_size:
        s = config.model.roi.pixel_size
        assert meta["models"]["object_grasp_heads"]["inputs"]["roi_pixels"]["shape"] == [
            "R", s, s, 3]
        assert meta["roi"]["pixel_widths"] == list(config.model.roi.pixel_widths)
    assert (meta["relation"]["head"], meta["relation"]["box_masks"]) == (rel.head, rel.box_masks)
    assert meta["relation"]["pixel_size"] == rel.pixel_size
    assert meta["relation"]["region_stats"] == rel.region_stats
    assert meta["relation"]["gated_regions"] == rel.gated_regions
    gated = [k for k in ("rel_pixels", "rel_region")
             if "gate" in variables["params"].get(k, {})]
    assert gated == ([k for k in ("rel_pixels", "rel_region") if k in variables["params"]]
                     if rel.gated_regions else [])
    stem_out = meta["models"]["backbone_rpn"]["outputs"].get("stem_features")
    assert (stem_out is not None) == (rel.pixel_size > 0 and rel.pixel_source == "stem")
    if rel.pixel_size:
        s = rel.pixel_size
        cp = 3
        if rel.pixel_source == "stem":  # the stem's output: stride 4, the stem's width (8)
            cp = variables["params"]["backbone"]["stem"]["conv1"]["kernel"].shape[-1]
            assert stem_out["shape"] == ["N", hc // 4, wc // 4, cp]
            assert meta["relation"]["pixel_roi_align"]["spatial_scale"] == 0.25
        assert meta["relation"]["pixel_source"] == rel.pixel_source
        assert meta["models"]["relation_head"]["inputs"]["pair_pixels"]["shape"] == [
            "P", s, s, cp + 2]
        assert (meta["relation"]["pixel_widths"], meta["relation"]["pixel_embed"],
                meta["relation"]["pixel_dims"]) == (list(rel.pixel_widths), rel.pixel_embed,
                                                    list(rel.pixel_dims))
        json.dumps(meta)  # serialisable as export_onnx writes it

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
    context = model.cfg.roi.context_scale
    roi_pixels = model.cfg.roi.pixel_size
    rng = np.random.default_rng(2)
    hc, wc = model.canvas
    image = rng.uniform(0, 255, (1, hc, wc, 3)).astype(np.float32)
    xy = rng.uniform(0, [wc * 0.6, hc * 0.6], (1, 5, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(8, 40, (1, 5, 2))], -1).astype(np.float32)

    def net(m, image, boxes):
        feats, pixels = m.extract_with_pixels(image)
        pooled, logits, deltas = m.object_outputs(feats, boxes, image)
        g_deltas, g_logits = m.grasp_outputs(pooled)
        d = boxes.shape[1]
        rel, _ = m.relation_outputs(feats, boxes, jnp.ones((1, d), bool), pixels)
        pi, pj = ordered_pairs(d)
        unions = m.pool(feats, union_box(boxes[:, pi], boxes[:, pj], xp=jnp))
        # the recipe's context RoIs (NumPy-importable scaling, the network's RoIAlign)
        ctx = m.pool(feats, scale_about_centre(boxes, context, xp=jnp)) if context else unions
        # the recipe's RoI pixel crops: the normalised canvas, RoIAligned (aligned, scale 1)
        crops = (roi_align_per_image(normalise_image(image, m.cfg.backbone.style, xp=jnp),
                                     boxes, output_size=roi_pixels, spatial_scale=1.0,
                                     sampling_ratio=2, aligned=True)[0]
                 if roi_pixels else unions)
        return (pooled[0], logits[0], deltas[0], g_deltas[0], g_logits[0], rel[0], unions, ctx,
                crops)

    pooled, logits, deltas, g_deltas, g_logits, rel, unions, ctx, crops = jax.device_get(
        jax.jit(lambda v, i, b: model.apply(v, i, b, method=net))(variables, image, boxes))

    heads = ox.onnxruntime_session(protos["object_grasp_heads"])
    names = [o.name for o in heads.get_outputs()]
    want = dict(cls_logits=logits, box_deltas=deltas, grasp_deltas=g_deltas,
                grasp_logits=g_logits)
    for r in (5, 1):  # the same session at two values of the dynamic R
        feeds = {"pooled": np.asarray(pooled[:r])}
        if context:
            feeds["pooled_context"] = np.asarray(ctx[:r])
        if roi_pixels:
            feeds["roi_pixels"] = np.asarray(crops[:r])
        assert [i.name for i in heads.get_inputs()] == list(feeds)
        got = dict(zip(names, heads.run(names, feeds), strict=True))
        if context:  # the context RoIs reach the class logits (not the grasp head)
            blind = dict(zip(names, heads.run(names, dict(
                feeds, pooled_context=np.zeros_like(feeds["pooled_context"]))), strict=True))
            assert ox.max_relative_difference(blind["cls_logits"], got["cls_logits"]) > 1e-3
            np.testing.assert_array_equal(blind["grasp_deltas"], got["grasp_deltas"])
        _record(f"{tag}/composition/heads_R{r}",
                {k: ox.max_relative_difference(got[k], want[k][:r]) for k in names})

    first, second = ordered_pairs(5)
    feeds = {"pooled_objects": np.asarray(pooled), "pooled_unions": np.asarray(unions),
             "first": first.astype(np.int64), "second": second.astype(np.int64)}
    relation = ox.onnxruntime_session(protos["relation_head"])
    rel_cfg = model.cfg.relation
    b1, b2 = boxes[0, first], boxes[0, second]
    union = union_box(b1, b2, xp=np)
    with_masks = rel_cfg.box_masks or rel_cfg.region_stats
    if with_masks:  # the module docstring's recipe, in NumPy
        g = model.cfg.roi.pool_size
        feeds["union_masks"] = np.stack([box_coverage_grid(b1, union, g, xp=np),
                                         box_coverage_grid(b2, union, g, xp=np)], axis=-1)
        assert feeds["union_masks"].shape == (20, g, g, 2)
    s = rel_cfg.pixel_size
    cp = 3
    if s:  # the recipe again: normalised canvas (NumPy), RoIAlign (JAX here), NumPy masks
        x, scale = normalise_image(image, model.cfg.backbone.style, xp=np), 1.0
        assert isinstance(x, np.ndarray) and x.dtype == np.float32
        if rel_cfg.pixel_source == "stem":  # the backbone graph's stem_features, at 1/4
            backbone = ox.onnxruntime_session(protos["backbone_rpn"])
            (x,) = backbone.run(["stem_features"], {"image": image})
            scale, cp = 0.25, x.shape[-1]
        crops = np.asarray(roi_align(jnp.asarray(x), jnp.asarray(union),
                                     jnp.zeros(len(first), jnp.int32), output_size=s,
                                     spatial_scale=scale, sampling_ratio=2, aligned=True))
        feeds["pair_pixels"] = np.concatenate(
            [crops, box_coverage_grid(b1, union, s, xp=np)[..., None],
             box_coverage_grid(b2, union, s, xp=np)[..., None]], axis=-1).astype(np.float32)
        assert feeds["pair_pixels"].shape == (20, s, s, cp + 2)
    # the box masks, the pixel crops and the pixel masks each reach the logits (a graph
    # ignoring one would still fail the comparison)
    blanks = [("union_masks", slice(None))] if with_masks else []
    blanks += [("pair_pixels", slice(0, cp)), ("pair_pixels", slice(cp, cp + 2))] if s else []
    for k, ch in blanks:
        blank = feeds[k].copy()
        blank[..., ch] = 0.0
        (blind,) = relation.run(None, dict(feeds, **{k: blank}))
        assert ox.max_relative_difference(blind, rel) > 1e-3, (tag, k, ch)
    (got,) = relation.run(None, feeds)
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
    # the synthetic config's relation head (MLP branches, box masks, the pixel branch) and
    # test options, as the workdir's config has them
    from mtgrasp_jax.training.checkpoint import load_config

    cfg = load_config(tiny_workdir).model
    s = cfg.relation.pixel_size
    assert s > 0 and cfg.relation.box_masks
    rel = meta["relation"]
    assert (rel["head"], rel["box_masks"], rel["region_stats"], rel["pixel_size"]) == (
        "mlp", True, cfg.relation.region_stats, s)
    assert meta["test"]["refine_boxes"] == cfg.test.refine_boxes
    inputs = meta["models"]["relation_head"]["inputs"]
    assert list(inputs) == ["pooled_objects", "pooled_unions", "first", "second",
                            "union_masks", "pair_pixels"]
    assert inputs["pair_pixels"]["shape"] == ["P", s, s, 5]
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

