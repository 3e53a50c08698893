"""The per-part ONNX graphs of ``MultiTaskNet``, built node by node from its Flax variables.

``backbone_rpn``, ``object_grasp_heads``, ``relation_head`` and, with ``model.dedup``,
``dedup_head``: what each takes and returns, and the host-side steps between them, are in
``docs/onnx.md``.
"""

from __future__ import annotations

from mtgrasp_jax.onnx import graph as ops
from mtgrasp_jax.onnx.graph import Graph, value_info
from mtgrasp_jax.onnx.pair_cues import pair_pixels, region_stats

MODEL_NAMES = ("backbone_rpn", "object_grasp_heads", "relation_head")
PIXEL_CHANNELS = 3  # the pixel branch's crops: the normalised RGB canvas (+ 2 mask channels)


def _c4(model) -> int:
    from mtgrasp_jax.model.network import backbone_channels

    return backbone_channels(model.cfg.backbone)[0]


def relation_input_names(model) -> tuple[str, ...]:
    """The inputs of ``relation_head.onnx``, in order (``union_masks`` with box masks or
    region statistics only, ``pair_pixels`` with the pixel branch only)."""
    rel = model.cfg.relation
    names = ("pooled_objects", "pooled_unions", "first", "second")
    names += ("union_masks",) if rel.box_masks or rel.region_stats else ()
    return names + (("pair_pixels",) if rel.pixel_size else ())


def build_backbone_rpn(model, variables):
    """``image`` (N, Hc, Wc, 3) RGB 0..255 -> ``features``, ``rpn_logits``, ``rpn_deltas``."""
    from mtgrasp_jax.layers.image import pixel_normalisation
    from mtgrasp_jax.layers.resnet import LAYER_STRIDES, arch_spec, feature_size

    m = model.bind(variables)
    params, frozen = ops.split_variables(variables)
    bb = m.backbone
    hc, wc = model.canvas
    kind, sizes, width = arch_spec(bb.depth, bb.stage_sizes, bb.base_width)
    pbb, fbb = params["backbone"], frozen.get("backbone", {})
    g = Graph("backbone_rpn")

    # normalise_image, in its own order of operations, on NHWC
    n = pixel_normalisation(bb.style)
    x = "image"
    if n.channel_order == "BGR":
        x = g.op("Gather", [x, g.ints([2, 1, 0], "norm/bgr")], "norm/to_bgr", axis=3)
    if n.scale != 1.0:
        x = g.op("Mul", [x, g.const(n.scale, "norm/scale")], "norm/scaled")
    x = g.op("Sub", [x, g.const(n.mean, "norm/mean")], "norm/centred")
    if n.std != (1.0, 1.0, 1.0):
        x = g.op("Div", [x, g.const(n.std, "norm/std")], "norm/standardised")
    x = ops.nhwc_to_nchw(g, x, "norm/nchw")

    blocks = ops.Blocks(kind, bb.style == "caffe", bb.norm)
    weights = ops.Weights(pbb, fbb)
    x = ops.conv_norm(g, x, weights.child("stem"), "conv1", bb.norm, 2, True, "backbone/stem")
    ph, pw = ((v + 2 * 3 - 7) // 2 + 1 for v in (hc, wc))
    x = ops.max_pool_3x3_s2(g, x, ph, pw, bb.stem_pool, "backbone/stem/pool")
    for i, stride in enumerate(LAYER_STRIDES):
        name = f"layer{i + 1}"
        x = ops.stage(g, x, blocks, weights.child(name), sizes[i], stride, f"backbone/{name}")
    features = g.op("Transpose", [x], "features", perm=[0, 2, 3, 1])

    rpn = params["rpn"]
    a = m.rpn.num_anchors
    y = ops.conv(g, x, rpn["conv"]["kernel"], rpn["conv"]["bias"], 1, 1, "rpn/conv")
    y = g.op("Relu", [y], "rpn/relu")
    cls = ops.conv(g, y, rpn["cls"]["kernel"], rpn["cls"]["bias"], 1, 0, "rpn/cls")
    box = ops.conv(g, y, rpn["box"]["kernel"], rpn["box"]["bias"], 1, 0, "rpn/box")
    h, w = (feature_size(v, bb.stem_pool) for v in (hc, wc))
    logits = g.op("Reshape", [ops.nchw_to_nhwc(g, cls, "rpn/cls_nhwc"),
                              g.ints([0, h * w * a], "rpn/cls_shape")], "rpn_logits")
    deltas = g.op("Reshape", [ops.nchw_to_nhwc(g, box, "rpn/box_nhwc"),
                              g.ints([0, h * w * a, 4], "rpn/box_shape")], "rpn_deltas")
    c4 = width * 4 * (4 if kind == "bottleneck" else 1)
    return g.model(
        [value_info("image", ["N", hc, wc, 3])],
        [value_info(features, ["N", h, w, c4]), value_info(logits, ["N", h * w * a]),
         value_info(deltas, ["N", h * w * a, 4])],
        doc="MultiTaskNet.extract + RPN head: RGB 0..255 canvas -> C4 features (NHWC), RPN logits "
            "and deltas ordered (y, x, a).")


def _variables(tree: dict, module) -> dict:
    """The part of a variable collection under a bound ``module``'s path."""
    for name in module.path:
        tree = tree.get(name, {})
    return tree


def _roi_branch(g: Graph, nhwc: str, nchw: str | None, channels: int, grid: int, module,
                params: dict, frozen: dict) -> str:
    """A RoI feature branch (``layers/roi_mlp.RoIBranch``) on pooled RoIs -> (R, F) vectors:
    a conv5 copy + spatial mean on the ``nchw`` input, or an ``RoIMLP`` on the ``nhwc`` one
    of ``channels``."""
    from mtgrasp_jax.layers.resnet import ResNetConv5Head

    name = module.name
    if isinstance(module, ResNetConv5Head):
        y = ops.conv5(g, nchw, module, _variables(params, module), _variables(frozen, module),
                      name)
        return ops.spatial_mean(g, y, f"{name}/mean")
    return ops.roi_mlp(g, nhwc, channels, grid, module, _variables(params, module), name)


def _grasp_head(g: Graph, x: str, head, params: dict, frozen: dict) -> tuple[str, str]:
    """``perception.grasp.GraspHead`` on NCHW ``x``: its bottlenecks (the convs of
    ``Bottleneck.CONVS``, BatchNorm folded), then the ``reg`` and ``cls`` convs."""
    from mtgrasp_jax.perception.grasp import Bottleneck

    pg, fg = _variables(params, head), _variables(frozen, head)
    z = x
    last = Bottleneck.CONVS[-1][0]
    for i in range(head.num_blocks):
        blk, name = f"block{i}", f"grasp_head/block{i}"
        t = z
        for n, size in Bottleneck.CONVS:
            kernel, bias = ops.layer_folded(pg[blk], fg.get(blk, {}), f"conv{n}", f"bn{n}")
            t = ops.conv(g, t, kernel, bias, 1, size // 2, f"{name}/conv{n}")
            if n != last:
                t = g.op("Relu", [t], f"{name}/relu{n}")
        z = g.op("Relu", [g.op("Add", [z, t], f"{name}/residual")], f"{name}/out")
    reg = ops.conv(g, z, pg["reg"]["kernel"], pg["reg"]["bias"], 1, 1, "grasp_head/reg")
    cls = ops.conv(g, z, pg["cls"]["kernel"], pg["cls"]["bias"], 1, 1, "grasp_head/cls")
    return reg, cls


def build_object_grasp_heads(model, variables):
    """``pooled`` (R, g, g, C4) -> ``cls_logits``, ``box_deltas``, ``grasp_deltas``,
    ``grasp_logits``: the object branch's layers (``ObjectBranch.layers``: ``obj_conv5`` +
    spatial mean or ``obj_mlp``, then ``object_head``) and the grasp branch's head."""
    m = model.bind(variables)
    params, frozen = ops.split_variables(variables)
    gs = int(model.cfg.roi.pool_size)
    c4 = _c4(model)
    nc = model.num_classes
    k = m.grasp.grasp_head.k
    g = Graph("object_grasp_heads")
    x = ops.nhwc_to_nchw(g, "pooled", "pooled_nchw")

    features, head = m.objects.layers()
    y = _roi_branch(g, "pooled", x, c4, gs, features, params, frozen)
    ph = _variables(params, head)
    cls = g.op("Identity", [ops.dense(g, y, ph["cls"], "object_head/cls")], "cls_logits")
    box = g.op("Reshape", [ops.dense(g, y, ph["box"], "object_head/box"),
                           g.ints([0, nc, 4], "object_head/box_shape")], "box_deltas")

    reg, gcl = _grasp_head(g, x, m.grasp.grasp_head, params, frozen)
    n = gs * gs * k
    gd = g.op("Reshape", [ops.nchw_to_nhwc(g, reg, "grasp_head/reg_nhwc"),
                          g.ints([0, n, 5], "grasp_head/reg_shape")], "grasp_deltas")
    gl = g.op("Reshape", [ops.nchw_to_nhwc(g, gcl, "grasp_head/cls_nhwc"),
                          g.ints([0, n, 2], "grasp_head/cls_shape")], "grasp_logits")
    return g.model(
        [value_info("pooled", ["R", gs, gs, c4])],
        [value_info(cls, ["R", nc]), value_info(box, ["R", nc, 4]),
         value_info(gd, ["R", n, 5]), value_info(gl, ["R", n, 2])],
        doc=f"object_head({features.name}(pooled)) and grasp_head(pooled) on RoIAligned C4 "
            "features.")


def build_relation_head(model, variables):
    """``pooled_objects`` (D, g, g, C4), ``pooled_unions`` (P, g, g, C4), ``first``,
    ``second`` (P,) int64 [, ``union_masks`` (P, g, g, 2) with ``relation.box_masks`` or
    ``relation.region_stats``] [, ``pair_pixels`` (P, s, s, 5) with ``relation.pixel_size =
    s > 0``] -> ``relation_logits`` (P, 3): ``OP2L.logits`` for one image, walking the
    stage's ``branches`` and ``union_cues`` in their order."""
    from onnx import TensorProto

    from mtgrasp_jax.labels import NUM_RELATIONS

    m = model.bind(variables)
    op2l = m.relation
    params, frozen = ops.split_variables(variables)
    gs = int(model.cfg.roi.pool_size)
    c4 = _c4(model)
    kind = op2l.branch.kind
    masks, s = op2l.cues.box_masks, op2l.cues.pixel_size
    region = op2l.cues.region is not None
    g = Graph("relation_head")
    xo, xu, cu = "pooled_objects", "pooled_unions", c4
    xo_nchw = xu_nchw = None
    if kind == "conv5":  # (model.options.check_model_config: no box masks with conv5 branches)
        xo_nchw = ops.nhwc_to_nchw(g, xo, "objects_nchw")
        xu_nchw = ops.nhwc_to_nchw(g, xu, "unions_nchw")
    elif masks:  # the masks are two extra channels of the union branch (NHWC, last axis)
        xu = g.op("Concat", [xu, "union_masks"], "unions_masked", axis=3)
        cu = c4 + 2
    feats = []
    for module, pick in op2l.branches():
        x, x_nchw, channels = (xu, xu_nchw, cu) if pick is None else (xo, xo_nchw, c4)
        y = _roi_branch(g, x, x_nchw, channels, gs, module, params, frozen)
        if pick is not None:
            y = g.op("Gather", [y, pick], f"{module.name}/gather", axis=0)
        feats.append(y)
    for module, what in op2l.union_cues():  # the union vector: [union branch, cues...]
        if what == "unions":
            feats.append(region_stats(g, "pooled_unions", "union_masks", module,
                                      _variables(params, module), module.name))
        else:
            feats.append(pair_pixels(g, "pair_pixels", PIXEL_CHANNELS + 2, module,
                                     _variables(params, module), module.name))
    x = g.op("Concat", feats, "relation_head/concat", axis=1)
    head = op2l.relation_head
    pr = _variables(params, head)
    x = ops.dense_relu_stack(g, x, pr, len(head.hidden), "relation_head",
                             _variables(frozen, head))
    out = g.op("Identity", [ops.dense(g, x, pr["cls"], "relation_head/cls")], "relation_logits")
    inputs = [value_info("pooled_objects", ["D", gs, gs, c4]),
              value_info("pooled_unions", ["P", gs, gs, c4]),
              value_info("first", ["P"], TensorProto.INT64),
              value_info("second", ["P"], TensorProto.INT64)]
    if masks or region:
        inputs.append(value_info("union_masks", ["P", gs, gs, 2]))
    if s > 0:
        inputs.append(value_info("pair_pixels", ["P", s, s, PIXEL_CHANNELS + 2]))
    assert [i.name for i in inputs] == list(relation_input_names(model))
    return g.model(
        inputs, [value_info(out, ["P", NUM_RELATIONS])],
        doc=f"OP2L relation head: o1 / o2 {kind} branches per object gathered by first / "
            "second, union branch per pair" + (" (with the o1 / o2 box masks)" if masks else "")
            + (", region statistics per pair (union RoI + masks)" if region else "")
            + (", pixel branch per pair (union crop + masks)" if s > 0 else "")
            + ", concat, MLP.")


def build_dedup_head(model, variables):
    """``pooled_detections`` (K, g, g, C4), ``pair_geometry`` (P, G) float32
    (``perception.dedup.pair_geometry`` rows of the pairs), ``first``, ``second`` (P,) int64 ->
    ``duplicate_logits`` (P,): ``dedup.DuplicateHead`` with its per-detection Dense run once
    per detection and gathered by ``first`` / ``second``."""
    from onnx import TensorProto

    from mtgrasp_jax.perception.dedup import NUM_GEOMETRY

    m = model.bind(variables)
    params, _ = ops.split_variables(variables)
    head = m.dedup.dedup_head
    p = _variables(params, head)
    gs = int(model.cfg.roi.pool_size)
    c4 = _c4(model)
    geo = NUM_GEOMETRY + 2 * model.num_classes
    g = Graph("dedup_head")
    x = g.op("Reshape", ["pooled_detections", g.ints([-1, gs * gs * c4], "dedup/flat_shape")],
             "dedup/flat")
    v = g.op("Relu", [ops.dense(g, x, p["obj"], "dedup/obj")], "dedup/obj_relu")
    vi = g.op("Gather", [v, "first"], "dedup/first", axis=0)
    vj = g.op("Gather", [v, "second"], "dedup/second", axis=0)
    z = g.op("Concat", [vi, vj, "pair_geometry"], "dedup/concat", axis=1)
    z = ops.dense_relu_stack(g, z, p, len(head.dims), "dedup")
    logit = ops.dense(g, z, p["out"], "dedup/out")
    out = g.op("Reshape", [logit, g.ints([-1], "dedup/out_shape")], "duplicate_logits")
    inputs = [value_info("pooled_detections", ["K", gs, gs, c4]),
              value_info("pair_geometry", ["P", geo]),
              value_info("first", ["P"], TensorProto.INT64),
              value_info("second", ["P"], TensorProto.INT64)]
    return g.model(inputs, [value_info(out, ["P"])],
                   doc="model.dedup: per-detection Dense + ReLU, gathered per pair, concat with "
                       "the pair geometry, MLP -> a logit of 'second duplicates first'.")


BUILDERS = {"backbone_rpn": build_backbone_rpn, "object_grasp_heads": build_object_grasp_heads,
            "relation_head": build_relation_head, "dedup_head": build_dedup_head}


def model_names(model) -> tuple[str, ...]:
    """The graphs exported for ``model``: ``MODEL_NAMES``, + ``dedup_head`` with
    ``model.dedup``."""
    return MODEL_NAMES + (("dedup_head",) if model.cfg.dedup.enabled else ())


def build_models(model, variables, check: bool = True) -> dict:
    """The ``onnx.ModelProto`` of :func:`model_names` (``docs/onnx.md``), validated by
    onnx.checker unless ``check`` is False."""
    import onnx

    out = {}
    for name in model_names(model):
        proto = BUILDERS[name](model, variables)
        if check:
            onnx.checker.check_model(proto, full_check=True)
        out[name] = proto
    return out
