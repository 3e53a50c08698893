"""The ONNX graphs built from the Flax variables give the JAX outputs in onnxruntime.

Random weights (every leaf drawn at random: He-scaled kernels, non-trivial FrozenBN statistics
and GroupNorm affines, non-zero biases) on the tree of ``init_state``, for network layouts that
cover both norms, both styles, basic and bottleneck blocks, non-square canvases, both RoI /
relation head kinds (conv5, mlp), the relation box masks (on the mlp union branch), the pixel
branch (with and without its 3x3 convs, on mlp and conv5 relation heads, torchvision and caffe
input normalisation), the region statistics (with and without box masks) and the dedup graph.

Each graph is checked against ``jax_reference`` on random inputs (``compare_with_onnxruntime``)
and against the network's own composition (``object_outputs`` / ``relation_outputs`` /
``Dedup``) on real RoIAlign outputs, with the box masks, pixel crops and pair geometry
computed on the host as ``docs/onnx.md``'s recipe says.

Tolerance: max |onnx - jax| / max |jax| < TOL per output (measured: a few 1e-6 at most).
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_setup import tiny_config

from mtgrasp_jax import onnx_export as ox
from mtgrasp_jax.geometry.boxes import box_coverage_grid, union_box
from mtgrasp_jax.layers.image import normalise_image
from mtgrasp_jax.model.network import backbone_channels, build_model
from mtgrasp_jax.ops.roi_align import roi_align
from mtgrasp_jax.perception.dedup import pair_geometry
from mtgrasp_jax.reasoning.relation import ordered_pairs
from mtgrasp_jax.training.step import init_state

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
DEDUP = dict(dedup=True)
VARIANTS = {
    # (norm, style, depth, canvas, head settings (default: conv5 heads, no box masks, no pixel
    # branch, no region statistics, no dedup; the synthetic config the tests start from has
    # mlp heads, box masks, pixels and region statistics))
    "group-torchvision-basic": ("group", "torchvision", "tiny", (96, 96), {}),
    "frozen_bn-caffe-bottleneck-dedup": ("frozen_bn", "caffe", "50", (96, 112), dict(DEDUP)),
    "group-torchvision-bottleneck": ("group", "torchvision", "50", (64, 80), {}),
    "frozen_bn-torchvision-basic": ("frozen_bn", "torchvision", "tiny", (80, 64), {}),
    "mlp-heads-box_masks-pixels-region-dedup": (
        "group", "torchvision", "tiny", (96, 80),
        dict(MLP_HEADS, box_masks=True, **PIXELS, **REGION, **DEDUP)),
    "mlp-heads-box_masks-pixels_no_convs-caffe": (
        "frozen_bn", "caffe", "tiny", (80, 96),
        dict(MLP_HEADS, box_masks=True, **dict(PIXELS, pixel_widths=()))),
    "conv5-caffe-pixels": ("frozen_bn", "caffe", "tiny", (64, 96), dict(PIXELS)),
    "conv5-region": ("group", "torchvision", "tiny", (80, 80), dict(REGION)),
    # the paper configs' head BatchNorms, which the export folds into the layer before them
    "conv5-caffe-head_batch_norms": ("frozen_bn", "caffe", "tiny", (80, 80),
                                     dict(trunk_norm="eval_bn", mlp_norm="batch_norm")),
}


@pytest.fixture(scope="module", params=list(VARIANTS))
def variant(request, tmp_path_factory):
    norm, style, depth, canvas, heads = VARIANTS[request.param]
    c = tiny_config(tmp_path_factory.mktemp("unused"))
    b = c.model.backbone
    b.norm, b.style, b.depth = norm, style, depth
    b.stage_sizes, b.base_width, b.conv5_blocks = (1, 1, 1), 8, 1
    c.data.canvas = canvas
    roi, rel, dd = c.model.roi, c.model.relation, c.model.dedup
    roi.head = heads.get("roi_head", "conv5")
    roi.mlp_dims = heads.get("roi_mlp_dims", roi.mlp_dims)
    rel.head = heads.get("rel_head", "conv5")
    rel.mlp_dims = heads.get("rel_mlp_dims", rel.mlp_dims)
    rel.box_masks = heads.get("box_masks", False)
    rel.pixel_size = heads.get("pixel_size", 0)  # explicit: the synthetic config has 24
    rel.region_stats = heads.get("region_stats", False)
    for k in ("pixel_widths", "pixel_embed", "pixel_dims", "region_embed", "region_dims"):
        setattr(rel, k, heads.get(k, getattr(rel, k)))
    dd.enabled = heads.get("dedup", False)
    dd.obj_dim, dd.dims = 12, (7, 5)
    c.model.grasp.trunk_norm = heads.get("trunk_norm", "none")
    rel.mlp_norm = heads.get("mlp_norm", "none")
    model = build_model(c)
    variables = _random_variables(c, model, seed=len(request.param))
    assert ("rel_pixels" in variables["params"]) == (rel.pixel_size > 0)
    assert ("rel_region" in variables["params"]) == rel.region_stats
    assert ("dedup_head" in variables["params"]) == dd.enabled
    # the head BatchNorms' running statistics are there to fold (random, as every leaf)
    for head, on in (("grasp_head", c.model.grasp.trunk_norm != "none"),
                     ("relation_head", rel.mlp_norm != "none")):
        assert bool(jax.tree_util.tree_leaves(variables["frozen"].get(head, {}))) == on, head
    if norm == "frozen_bn":
        assert jax.tree_util.tree_leaves(variables["frozen"])
    protos = ox.build_models(model, variables)  # onnx.checker(full_check=True) inside
    return request.param, c, model, variables, protos


def test_graphs_match_jax_on_random_inputs(variant):
    tag, config, model, variables, protos = variant
    dedup = config.model.dedup.enabled
    assert tuple(protos) == ox.model_names(model) == ox.MODEL_NAMES + (
        ("dedup_head",) if dedup else ())
    diffs = ox.compare_with_onnxruntime(model, variables, protos, seed=1)
    assert set(diffs) == set(protos)
    for name, d in diffs.items():
        _record(f"{tag}/{name}", d)

    # the graphs' inputs and the metadata follow the config
    rel = config.model.relation
    inputs = [i.name for i in protos["relation_head"].graph.input]
    assert inputs == list(ox.relation_input_names(model))
    assert inputs[:4] == ["pooled_objects", "pooled_unions", "first", "second"]
    assert ("union_masks" in inputs) == (rel.box_masks or rel.region_stats)
    assert ("pair_pixels" in inputs) == (rel.pixel_size > 0)
    assert [i.name for i in protos["object_grasp_heads"].graph.input] == ["pooled"]
    meta = ox.metadata(config, model, protos, [f"c{i}" for i in range(model.num_classes)])
    json.dumps(meta, allow_nan=False)  # serialisable as export_onnx writes it
    assert meta["roi"]["head"] == config.model.roi.head
    assert meta["feature_stride"] == 16 and meta["roi"]["spatial_scale"] == 1 / 16
    hc, wc = model.canvas
    assert meta["models"]["backbone_rpn"]["outputs"]["features"]["shape"] == [
        "N", hc // 16, wc // 16, backbone_channels(config.model.backbone)[0]]
    assert list(meta["models"]["backbone_rpn"]["outputs"]) == [
        "features", "rpn_logits", "rpn_deltas"]
    assert (meta["relation"]["head"], meta["relation"]["box_masks"],
            meta["relation"]["region_stats"], meta["relation"]["pixel_size"]) == (
        rel.head, rel.box_masks, rel.region_stats, rel.pixel_size)
    assert list(meta["models"]["relation_head"]["inputs"]) == inputs
    if rel.pixel_size:
        s = rel.pixel_size
        assert meta["models"]["relation_head"]["inputs"]["pair_pixels"]["shape"] == [
            "P", s, s, 5]
        assert (meta["relation"]["pixel_widths"], meta["relation"]["pixel_embed"],
                meta["relation"]["pixel_dims"]) == (list(rel.pixel_widths), rel.pixel_embed,
                                                    list(rel.pixel_dims))
    assert meta["dedup"]["enabled"] == dedup
    if dedup:
        assert meta["dedup"]["max_detections"] == config.model.dedup.max_detections
        assert meta["models"]["dedup_head"]["inputs"]["pair_geometry"]["shape"] == [
            "P", meta["dedup"]["num_geometry"] + 2 * model.num_classes]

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
    """Pooled features from the network's own RoIAlign; dynamic R; relation pairs gathered;
    the host-side inputs (masks, pixel crops, pair geometry) as docs/onnx.md computes them."""
    tag, _, model, variables, protos = variant
    dedup = model.cfg.dedup.enabled
    rng = np.random.default_rng(2)
    hc, wc = model.canvas
    image = rng.uniform(0, 255, (1, hc, wc, 3)).astype(np.float32)
    xy = rng.uniform(0, [wc * 0.6, hc * 0.6], (1, 5, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(8, 40, (1, 5, 2))], -1).astype(np.float32)
    classes = rng.integers(1, model.num_classes, (1, 5)).astype(np.int32)
    scores = np.sort(rng.uniform(0.3, 1.0, (1, 5)))[:, ::-1].astype(np.float32)

    def net(m, image, boxes, classes, scores):
        feats = m.extract(image)
        pooled, logits, deltas = m.object_outputs(feats, boxes)
        g_deltas, g_logits = m.grasp_outputs(pooled)
        d = boxes.shape[1]
        valid = jnp.ones((1, d), bool)
        rel, _ = m.relation_outputs(feats, boxes, valid, image)
        pi, pj = ordered_pairs(d)
        unions = m.objects.pooler(feats, union_box(boxes[:, pi], boxes[:, pj], xp=jnp))
        dup = m.dedup(feats, boxes, classes, scores, valid)[0] if dedup else rel
        return pooled[0], logits[0], deltas[0], g_deltas[0], g_logits[0], rel[0], unions, dup

    pooled, logits, deltas, g_deltas, g_logits, rel, unions, dup = jax.device_get(
        jax.jit(lambda v, *a: model.apply(v, *a, method=net))(variables, image, boxes, classes,
                                                               scores))

    heads = ox.onnxruntime_session(protos["object_grasp_heads"])
    names = [o.name for o in heads.get_outputs()]
    want = dict(cls_logits=logits, box_deltas=deltas, grasp_deltas=g_deltas,
                grasp_logits=g_logits)
    for r in (5, 1):  # the same session at two values of the dynamic R
        got = dict(zip(names, heads.run(names, {"pooled": np.asarray(pooled[:r])}), strict=True))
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
    if with_masks:  # the recipe, in NumPy
        g = model.cfg.roi.pool_size
        feeds["union_masks"] = np.stack([box_coverage_grid(b1, union, g, xp=np),
                                         box_coverage_grid(b2, union, g, xp=np)], axis=-1)
        assert feeds["union_masks"].shape == (20, g, g, 2)
    s = rel_cfg.pixel_size
    if s:  # the recipe again: normalised canvas (NumPy), RoIAlign (JAX here), NumPy masks
        x = normalise_image(image, model.cfg.backbone.style, xp=np)
        assert isinstance(x, np.ndarray) and x.dtype == np.float32
        crops = np.asarray(roi_align(jnp.asarray(x), jnp.asarray(union),
                                     jnp.zeros(len(first), jnp.int32), output_size=s,
                                     spatial_scale=1.0, sampling_ratio=2, aligned=True))
        feeds["pair_pixels"] = np.concatenate(
            [crops, box_coverage_grid(b1, union, s, xp=np)[..., None],
             box_coverage_grid(b2, union, s, xp=np)[..., None]], axis=-1).astype(np.float32)
        assert feeds["pair_pixels"].shape == (20, s, s, 5)
    (got,) = relation.run(None, feeds)
    assert got.shape == rel.shape == (20, 3)
    err = ox.max_relative_difference(got, rel)
    _record(f"{tag}/composition/relation", {"relation_logits": err})
    # the box masks, the pixel crops and the pixel masks each reach the logits, by far more
    # than the graph's error (a graph ignoring one would still pass the comparison above)
    blanks = [("union_masks", slice(None))] if with_masks else []
    blanks += [("pair_pixels", slice(0, 3)), ("pair_pixels", slice(3, 5))] if s else []
    for k, ch in blanks:
        blank = feeds[k].copy()
        blank[..., ch] = 0.0
        (blind,) = relation.run(None, dict(feeds, **{k: blank}))
        effect = ox.max_relative_difference(blind, got)
        assert effect > max(100 * err, 1e-5), (tag, k, ch, effect, err)

    if dedup:  # the recipe's duplicate step: the pairs i < j, NumPy pair geometry
        k = min(model.cfg.dedup.max_detections, 5)
        i, j = np.triu_indices(k, 1)
        geo = pair_geometry(boxes[:, :k], scores[:, :k], classes[:, :k], model.num_classes,
                            xp=np)[0]
        (got,) = ox.onnxruntime_session(protos["dedup_head"]).run(None, {
            "pooled_detections": np.asarray(pooled[:k]), "pair_geometry": geo[i, j],
            "first": i.astype(np.int64), "second": j.astype(np.int64)})
        assert got.shape == (len(i),) and np.ptp(got) > 0
        _record(f"{tag}/composition/dedup",
                {"duplicate_logits": ox.max_relative_difference(got, dup[0, i, j])})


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
