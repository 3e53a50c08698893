"""Export the network's dense parts to ONNX, built node by node from the Flax variables.

    python -m mtgrasp_jax.onnx_export --ckpt DIR --out FOLDER [--step N] [--verify]

writes into FOLDER (each file atomically, ``metadata.json`` last):

* ``backbone_rpn.onnx``: ``image`` (N, Hc, Wc, 3) float32 RGB in [0, 255] (the canvas, N = 1
  in practice) -> ``features`` (N, h, w, C4) NHWC, ``rpn_logits`` (N, h*w*A) (objectness,
  sigmoid) and ``rpn_deltas`` (N, h*w*A, 4), ordered (y, x, a): exactly
  ``MultiTaskNet.extract`` (including the style's input normalisation) followed by
  ``MultiTaskNet.rpn``; with the pixel branch on the stem (``relation.pixel_source = "stem"``)
  also ``stem_features`` (N, h4, w4, Cs), the stem's output (``extract_with_pixels``).
* ``object_grasp_heads.onnx``: ``pooled`` (R, g, g, C4) (RoIAlign output, g = roi.pool_size,
  dynamic R) -> ``cls_logits`` (R, C), ``box_deltas`` (R, C, 4)
  (``object_head(roi_vectors("obj", .))``: ``obj_conv5`` + spatial mean, or ``obj_mlp`` on the
  NHWC RoI flattened (y, x, c) when ``roi.head = "mlp"``) and ``grasp_deltas`` (R, g*g*k, 5),
  ``grasp_logits`` (R, g*g*k, 2) (``grasp_head``, ordered (iy, ix, a); index 1 of the logits =
  graspable). With ``roi.context_scale = k > 0`` a second input ``pooled_context`` (R, g, g,
  C4): the RoIAlign of each RoI scaled by k about its centre (step 3); the object branch sees
  the channel concatenation (pooled, pooled_context), the grasp head ``pooled`` alone.
  With ``roi.pixel_size = s > 0`` another input ``roi_pixels`` (R, s, s, 3): the normalised
  canvas RoIAligned over each RoI at s x s (step 3); it goes through ``heads.RoIPixelBranch``
  (3x3 convs + ReLU, the first at stride 1, the others at stride 2, down to g x g) and is
  concatenated after the pooled features (and the context) before the object branch.
* ``relation_head.onnx``: ``pooled_objects`` (D, g, g, C4) (RoIAlign of the D detections),
  ``pooled_unions`` (P, g, g, C4) (RoIAlign of the union boxes of the P pairs), ``first`` and
  ``second`` (P,) int64 (indices of each pair's o1 and o2 into the D objects), and, only with
  ``relation.box_masks`` or ``relation.region_stats``, ``union_masks`` (P, g, g, 2) float32 (the
  share of each RoIAlign bin of the union box covered by o1's box, channel 0, and by o2's, channel
  1; step 6), and, only with the pixel branch (``relation.pixel_size = s > 0``), ``pair_pixels`` (P,
  s, s, Cp + 2) float32 (the normalised canvas, Cp = 3, or ``stem_features``, Cp = Cs, RoIAligned
  over each pair's union box at s x s, then the coverage masks of o1 and o2 at s x s as the last
  two channels; step 6) ->
  ``relation_logits`` (P, 3) (PARENT, CHILD, NONE of o1 w.r.t. o2). The o1 / o2 branches (conv5 +
  spatial mean, or ``RoIMLP`` when ``relation.head = "mlp"``) run once per object and are gathered
  by ``first`` / ``second``, like ``MultiTaskNet.relation_outputs``; the masks enter the union
  branch as ``MultiTaskNet.add_box_masks`` does (two extra channels of an MLP branch's input, or the
  1x1 conv ``rel_mask_proj`` added to a conv5 branch's input); ``pair_pixels`` goes through
  ``heads.PairPixelBranch`` (3x3 convs + ReLU, none with ``pixel_widths = ()``, a 1x1
  embedding, its means over the overlap / o1-only / o2-only regions, an MLP), whose vector is
  concatenated after the union branch's (``MultiTaskNet.pair_pixel_vectors``). With
  ``relation.region_stats`` the raw ``pooled_unions`` and ``union_masks`` also go through
  ``heads.RegionStatsBranch`` (1x1 embedding, the same region means, an MLP), concatenated
  between the union branch's vector and the pixel branch's.
* ``dedup_head.onnx`` (only with ``model.dedup``): ``pooled_detections`` (K, g, g, C4),
  ``pair_geometry`` (P, G), ``first``, ``second`` (P,) int64 -> ``duplicate_logits`` (P,):
  ``model.dedup.DuplicateHead`` (step 4b).
* ``metadata.json``: class names, canvas, resize rule, anchor / RoI / decode / NMS parameters,
  thresholds, relation ids, the RoI / relation head kinds (``roi.head``, ``relation.head``,
  ``relation.box_masks``, ``relation.region_stats``, ``relation.gated_regions``), the pixel branch
  (``relation.pixel_size``, 0 = off, its ``pixel_source``, ``pixel_widths``, ``pixel_embed``,
  ``pixel_dims`` and ``pixel_roi_align``), and each model's inputs and outputs.

Graphs are opset 17 (IR version 8), float32, NCHW inside (Transpose at the NHWC inputs and
outputs). FrozenBatchNorm is folded into the preceding convolution (per output channel
``a = scale / sqrt(var + 1e-5)``, ``b = bias - mean * a``); GroupNorm (``norm='group'``) is
decomposed into Reshape / ReduceMean / Sub / Mul / Sqrt / Div with flax's epsilon 1e-6 and the
per-channel affine after it (ONNX's own GroupNormalization changed its semantics at opset 21).
The stem's max pool is Pad(-inf) + MaxPool VALID, the same as the JAX code. A ``bfloat16``
model is exported in float32.

What an ONNX user does with the raw outputs (the steps of ``MultiTaskNet.predict``; canvas
pixels, x1y1x2y2 boxes, ``(cx, cy, w, h, theta)`` grasps in degrees). Everything named here is
NumPy-importable from this package unless marked JAX; ``metadata.json`` holds every parameter:

1. Resize the RGB image (bilinear) by ``scale = min(short_side / min(h, w), max_size /
   max(h, w), Hc / h, Wc / w)`` and place it top-left in a zero canvas:
   ``mtgrasp_jax.data.augment.resize_and_pad`` (what ``Predictor.prepare`` calls; it also
   gives the valid size (rh, rw) inside the canvas); run ``backbone_rpn``.
2. Proposals: ``anchors = mtgrasp_jax.ops.anchors.rpn_anchors(h, w, stride=feature_stride,
   base_size, scales, ratios)`` (``metadata.json``: 16, or 8 with ``backbone.feature_stride``;
   ordered (y, x, a) like the outputs); ``boxes =
   mtgrasp_jax.geometry.boxes.decode(rpn_deltas[0], anchors, xp=np)``;
   ``geometry.boxes.clip_to_image(boxes, rh, rw, xp=np)`` with the valid (resized) image size;
   drop boxes with a side below ``rpn.min_size``; take the ``rpn.pre_nms_test`` best by logit,
   NMS at ``rpn.nms_iou``, keep ``rpn.post_nms_test`` (``mtgrasp_jax.ops.nms.nms`` is JAX;
   ``torchvision.ops.nms`` is the same greedy NMS: IoU ``>`` threshold suppresses).
3. RoIAlign of the proposals on ``features`` with torchvision semantics (``aligned=False``,
   ``spatial_scale=1/feature_stride``, ``sampling_ratio=2``, output g x g; e.g.
   ``torchvision.ops.roi_align`` on the features transposed to NCHW, transposed back to
   NHWC; ``mtgrasp_jax.ops.roi_align.roi_align`` is JAX) -> ``pooled``; with
   ``roi.context_scale = k > 0`` (``metadata.json``) also ``pooled_context``, the same
   RoIAlign of ``geometry.boxes.scale_about_centre(rois, k, xp=np)`` (not clipped); with
   ``roi.pixel_size = s > 0`` also ``roi_pixels``, the RoIAlign of the rois on ``x =
   normalise_image(canvas, style, xp=np)`` (as step 6's pixel crops: ``aligned=True``,
   ``spatial_scale`` 1, ``sampling_ratio=2``, output s x s; ``metadata.json``
   ``roi.pixel_roi_align``); run ``object_grasp_heads``. With ``test.refine_boxes``
   (``metadata.json``), a second pass (``MultiTaskNet._view_detections``): each proposal
   moves to its decoded, clipped box (step 4's decode) of its best foreground class (argmax
   of ``softmax(cls_logits)[:, 1:]``, + 1); RoIAlign those boxes and run
   ``object_grasp_heads`` again; from here on the rois are the moved boxes, the grasp and
   box outputs are the second pass's, and the class probabilities are the mean of the two
   passes' softmax.
4. Detections: ``softmax(cls_logits)``; class-specific boxes ``geometry.boxes.decode(
   box_deltas, rois[:, None, :], stds=(0.1, 0.1, 0.2, 0.2), xp=np)`` (``roi.box_stds``), clip
   as above; class-wise NMS (``test.nms_iou``, classes >= 1, score > ``test.score_threshold``,
   the ``test.max_detections`` best over all classes: ``ops.nms.class_wise_nms`` semantics;
   e.g. ``torchvision.ops.batched_nms`` with the class as the group).
   4b. With ``model.dedup`` (``metadata.json`` ``dedup.enabled``): take the first K =
   ``dedup.max_detections`` detections, candidates those with score >
   ``dedup.score_threshold``; RoIAlign their boxes (step 3's settings) -> ``pooled_detections``
   (K, g, g, C4); ``geo = mtgrasp_jax.model.dedup.pair_geometry(boxes[None], scores[None],
   classes[None], num_classes, xp=np)[0]`` (NumPy; ``num_classes`` with the background);
   for the candidate pairs i < j, ``first = i``, ``second = j``, ``pair_geometry =
   geo[i, j]``; run ``dedup_head``; each candidate j's score becomes ``s_j * (1 - max_i
   sigmoid(logit(i, j)))`` (``model.dedup.rescore``), and all detections are re-sorted by
   score (a stable sort) before steps 5 and 6.
5. Grasps of each detection, from the grasp outputs of the proposal it came from (anchors
   of that proposal, not of the refined box): ``grasps =
   mtgrasp_jax.geometry.grasps.decode(grasp_deltas, mtgrasp_jax.ops.anchors.grasp_anchors(
   roi, grid=g, k=grasp.k, size=grasp.anchor_size, xp=np), grasp.k, grasp.std, xp=np)``;
   graspable probability ``softmax(grasp_logits)[..., 1]``; keep the ``grasp.top_n`` best.
6. Relations: the first ``relation.max_objects`` detections with score >
   ``relation.score_threshold``; for all ordered pairs (i, j), i != j (the order of
   ``model.network.ordered_pairs``), RoIAlign the detection boxes and the union boxes
   (``union = geometry.boxes.union_box(b[i], b[j], xp=np)``); with ``relation.box_masks``
   or ``relation.region_stats`` (``metadata.json``) also ``union_masks = np.stack([
   geometry.boxes.box_coverage_grid(b[i], union, g, xp=np),
   geometry.boxes.box_coverage_grid(b[j], union, g, xp=np)], axis=-1)`` (P, g, g, 2), from the
   same boxes the RoIAlign saw; with the pixel branch (``relation.pixel_size = s > 0``) also
   ``pair_pixels`` (P, s, s, Cp + 2): ``x = mtgrasp_jax.model.resnet.normalise_image(canvas,
   style, xp=np)`` (the canvas of step 1, ``style`` = ``backbone.style``; the module imports
   flax, ``pixel_normalisation(style)`` there holds the constants), or with
   ``relation.pixel_source = "stem"`` (``metadata.json``) ``x = stem_features`` of step 1,
   RoIAligned over ``union`` with torchvision semantics (``aligned=True``, ``spatial_scale``
   1 for the canvas, 1/4 for the stem, ``sampling_ratio=2``, output s x s: ``metadata.json``
   ``relation.pixel_roi_align``; e.g. ``torchvision.ops.roi_align`` on ``x`` transposed to
   NCHW, transposed back to NHWC; ``mtgrasp_jax.ops.roi_align.roi_align`` is JAX) -> crops
   (P, s, s, Cp), then
   ``np.concatenate([crops, box_coverage_grid(b[i], union, s, xp=np)[..., None],
   box_coverage_grid(b[j], union, s, xp=np)[..., None]], axis=-1)``; run ``relation_head``
   with ``first = i``, ``second = j``; ``softmax`` the logits into a (D, D, 3) matrix and
   average both directions: ``P'(i, j) = (P(i, j) + mirror(P(j, i))) / 2`` with mirror
   swapping PARENT and CHILD (``labels.combine_directions``, a JAX module; ids PARENT=0,
   CHILD=1, NONE=2 in ``mtgrasp_jax.labels``).
   6b. With ``test.tta_views = n > 1`` (``metadata.json``; ``MultiTaskNet.predict``): the
   first n views of ``mtgrasp_jax.model.tta.VIEWS`` ((horizontal, vertical) flips of the
   canvas within the valid (rh, rw) region, the padding left in place) each run
   ``backbone_rpn``; the proposals are the identity view's (step 2); steps 3-4 (both passes),
   4b and 6 pool from each view's features with the boxes flipped into it
   (``geometry.boxes.flip_boxes(boxes, rh, rw, horizontal, vertical, xp=np)``, its own
   inverse) and average over the views: the class probabilities, the decoded and clipped
   class boxes (flipped back), the duplicate probabilities and the relation probabilities;
   the grasps (step 5) are the identity view's.
7. Divide boxes and grasp centres/sizes by ``scale`` for original-image pixels.

Library: :func:`build_models` (dict of ``onnx.ModelProto``), :func:`export_onnx` (a model and
its variables -> folder), :func:`export_workdir` (a training workdir -> folder),
:func:`jax_reference` and :func:`compare_with_onnxruntime` (check a graph against the Flax
model).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

FORMAT = "mtgrasp_jax.onnx/1"
OPSET = 17
IR_VERSION = 8
GN_EPS = 1e-6  # flax.linen.GroupNorm's default epsilon (model/resnet._GroupNorm keeps it)
MODEL_NAMES = ("backbone_rpn", "object_grasp_heads", "relation_head")


# --------------------------------------------------------------------------- graph building
class _Graph:
    """A minimal builder of an ONNX graph: nodes, initializers, unique names."""

    def __init__(self, name: str):
        self.name = name
        self.nodes: list = []
        self.inits: list = []
        self._used: set[str] = set()

    def uniq(self, base: str) -> str:
        name, i = base, 1
        while name in self._used:
            name, i = f"{base}_{i}", i + 1
        self._used.add(name)
        return name

    def const(self, value, name: str, dtype=np.float32) -> str:
        from onnx import numpy_helper

        name = self.uniq(name)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(value, dtype=dtype),
                                                  name))
        return name

    def ints(self, values, name: str) -> str:
        return self.const(np.asarray(values), name, np.int64)

    def op(self, op_type: str, inputs, name: str, **attrs) -> str:
        from onnx import helper

        out = self.uniq(name)
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=out, **attrs))
        return out

    def model(self, inputs, outputs, doc: str = ""):
        from onnx import helper

        graph = helper.make_graph(self.nodes, self.name, inputs, outputs, initializer=self.inits)
        m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="mtgrasp_jax", ir_version=IR_VERSION,
                              doc_string=doc)
        return m


def _f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


def _group_count(c: int) -> int:
    """The number of groups the network's GroupNorm uses for c channels (its own rule)."""
    from mtgrasp_jax.model.resnet import groupnorm_groups

    return groupnorm_groups(c)


def _conv(g: _Graph, x: str, kernel, bias, stride: int, pad: int, name: str) -> str:
    """Conv on NCHW ``x`` with a flax HWIO kernel (and optional bias)."""
    k = _f32(kernel)
    w = g.const(k.transpose(3, 2, 0, 1), f"{name}/W")  # HWIO -> OIHW
    ins = [x, w]
    if bias is not None:
        ins.append(g.const(_f32(bias), f"{name}/B"))
    return g.op("Conv", ins, name, kernel_shape=[k.shape[0], k.shape[1]],
                strides=[stride, stride], pads=[pad, pad, pad, pad])


def _group_norm(g: _Graph, x: str, scale, bias, name: str) -> str:
    """flax GroupNorm over NCHW ``x``: per (sample, group) mean / variance over (C/G, H, W)."""
    c = int(np.shape(scale)[0])
    groups = _group_count(c)
    r = g.op("Reshape", [x, g.ints([0, groups, -1], f"{name}/group_shape")], f"{name}/grouped")
    mean = g.op("ReduceMean", [r], f"{name}/mean", axes=[2], keepdims=1)
    d = g.op("Sub", [r, mean], f"{name}/centred")
    var = g.op("ReduceMean", [g.op("Mul", [d, d], f"{name}/sq")], f"{name}/var", axes=[2],
               keepdims=1)
    std = g.op("Sqrt", [g.op("Add", [var, g.const(GN_EPS, f"{name}/eps")], f"{name}/var_eps")],
               f"{name}/std")
    n = g.op("Div", [d, std], f"{name}/normed")
    n = g.op("Reshape", [n, g.op("Shape", [x], f"{name}/shape")], f"{name}/ungrouped")
    y = g.op("Mul", [n, g.const(_f32(scale).reshape(1, c, 1, 1), f"{name}/scale")],
             f"{name}/scaled")
    return g.op("Add", [y, g.const(_f32(bias).reshape(1, c, 1, 1), f"{name}/bias")], name)


def _conv_norm(g: _Graph, x: str, params: dict, frozen: dict, conv: str, norm_name: str,
               norm: str, stride: int, relu: bool, name: str) -> str:
    """conv (no bias) -> FrozenBN (folded into the conv) or GroupNorm -> optional ReLU."""
    kernel = _f32(params[conv]["kernel"])
    pad = kernel.shape[0] // 2
    if norm == "frozen_bn":
        bn = frozen[norm_name]
        a = (np.asarray(bn["scale"], np.float64)
             / np.sqrt(np.asarray(bn["var"], np.float64) + _bn_eps()))
        b = np.asarray(bn["bias"], np.float64) - np.asarray(bn["mean"], np.float64) * a
        y = _conv(g, x, kernel.astype(np.float64) * a, b, stride, pad, f"{name}/{conv}")
    elif norm == "group":
        y = _conv(g, x, kernel, None, stride, pad, f"{name}/{conv}")
        gn = params[norm_name]["gn"]
        y = _group_norm(g, y, gn["scale"], gn["bias"], f"{name}/{norm_name}")
    else:
        raise ValueError(f"unknown norm {norm!r}")
    return g.op("Relu", [y], f"{name}/{conv}_relu") if relu else y


def _bn_eps() -> float:
    from mtgrasp_jax.model.resnet import BN_EPS

    return float(BN_EPS)


def _res_block(g: _Graph, x: str, kind: str, params: dict, frozen: dict, stride: int,
               stride_in_1x1: bool, norm: str, name: str) -> str:
    """Bottleneck / BasicBlock of model/resnet.py on NCHW ``x``."""

    def cn(inp, i, s, relu, conv=None, bn=None):
        return _conv_norm(g, inp, params, frozen, conv or f"conv{i}", bn or f"bn{i}", norm, s,
                          relu, name)

    if kind == "bottleneck":
        s1, s2 = (stride, 1) if stride_in_1x1 else (1, stride)
        y = cn(x, 1, s1, True)
        y = cn(y, 2, s2, True)
        y = cn(y, 3, 1, False)
    elif kind == "basic":
        y = cn(x, 1, stride, True)
        y = cn(y, 2, 1, False)
    else:
        raise ValueError(f"unknown block kind {kind!r}")
    sc = x
    if "downsample_conv" in params:
        sc = cn(x, 0, stride, False, conv="downsample_conv", bn="downsample_bn")
    elif stride != 1:
        raise ValueError(f"{name}: a strided block without a projection shortcut")
    return g.op("Relu", [g.op("Add", [y, sc], f"{name}/residual")], f"{name}/out")


def _stage(g: _Graph, x: str, kind: str, params: dict, frozen: dict, num_blocks: int,
           stride: int, stride_in_1x1: bool, norm: str, name: str) -> str:
    for j in range(num_blocks):
        blk = f"block_{j}"
        if blk not in params:
            raise ValueError(f"{name}: missing {blk} in the parameters")
        x = _res_block(g, x, kind, params[blk], frozen.get(blk, {}), stride if j == 0 else 1,
                       stride_in_1x1, norm, f"{name}/{blk}")
    if f"block_{num_blocks}" in params:
        raise ValueError(f"{name}: more than {num_blocks} blocks in the parameters")
    return x


def _max_pool_3x3_s2(g: _Graph, x: str, h: int, w: int, mode: str, name: str) -> str:
    """model/resnet.max_pool_3x3_s2 on NCHW ``x`` of spatial size (h, w): -inf Pad + VALID."""
    if mode == "pytorch":
        (pt, pb), (pl, pr) = (1, 1), (1, 1)
    elif mode == "caffe":
        (pt, pb), (pl, pr) = ((0, (-(n - 3)) % 2) if n >= 3 else (0, 3 - n) for n in (h, w))
    else:
        raise ValueError(f"unknown pool mode {mode!r}")
    pads = g.ints([0, 0, pt, pl, 0, 0, pb, pr], f"{name}/pads")
    x = g.op("Pad", [x, pads, g.const(-np.inf, f"{name}/neg_inf")], f"{name}/pad",
             mode="constant")
    return g.op("MaxPool", [x], name, kernel_shape=[3, 3], strides=[2, 2])


def _conv5(g: _Graph, x: str, head, params: dict, frozen: dict, name: str) -> str:
    """ResNetConv5Head (layer4) on NCHW ``x``; ``head`` is the bound Flax module."""
    from mtgrasp_jax.model.resnet import arch_spec

    kind, sizes, _ = arch_spec(head.depth, base_width=head.base_width)
    n = head.num_blocks if head.num_blocks is not None else sizes[3]
    return _stage(g, x, kind, params["layer4"], frozen.get("layer4", {}), n, head.stride,
                  head.style == "caffe", head.norm, f"{name}/layer4")


def _spatial_mean(g: _Graph, x: str, name: str) -> str:
    return g.op("ReduceMean", [x], name, axes=[2, 3], keepdims=0)


def _dense(g: _Graph, x: str, params: dict, name: str) -> str:
    return g.op("Gemm", [x, g.const(params["kernel"], f"{name}/W"),
                         g.const(params["bias"], f"{name}/B")], name)


def _roi_mlp(g: _Graph, x: str, channels: int, grid: int, head, params: dict, name: str) -> str:
    """``heads.RoIMLP`` on the NHWC RoIs ``x`` (R, g, g, channels): flatten row-major (y, x, c),
    as the JAX reshape does (so NOT the NCHW layout used elsewhere in the graphs), then
    Gemm + Relu per width of ``head.dims`` (the bound Flax module) -> (R, dims[-1])."""
    size = grid * grid * channels
    fan_in = int(np.shape(params["fc0"]["kernel"])[0])
    if fan_in != size:
        raise ValueError(f"{name}: fc0 takes {fan_in} inputs, the pooled RoIs flatten to "
                         f"{grid}*{grid}*{channels} = {size}")
    y = g.op("Reshape", [x, g.ints([-1, size], f"{name}/flat_shape")], f"{name}/flat")
    for i in range(len(head.dims)):
        y = g.op("Relu", [_dense(g, y, params[f"fc{i}"], f"{name}/fc{i}")], f"{name}/relu{i}")
    return y


def _pair_pixels(g: _Graph, x: str, channels: int, head, params: dict, name: str) -> str:
    """``heads.PairPixelBranch`` on the NHWC crops + masks ``x`` (P, s, s, Cp + 2), ``channels``
    = Cp + 2 -> (P, dims[-1]).

    NCHW inside: the masks are the last two channels (o1, o2); the 3x3 convs (stride 1, pad 1,
    ReLU) and the 1x1 ``embed`` see all the channels; with ``head.gated`` the 1x1 ``gate``
    conv on the last 3x3 conv's output; then ``_region_comparison`` and Gemm + Relu per width
    of ``head.dims`` (the bound Flax module)."""
    x = _nhwc_to_nchw(g, x, f"{name}/nchw")
    m1, m2 = _mask_channels(g, x, channels - 2, name)
    f = x
    for i in range(len(head.widths)):
        p = params[f"conv{i}"]
        f = g.op("Relu", [_conv(g, f, p["kernel"], p["bias"], 1, 1, f"{name}/conv{i}")],
                 f"{name}/relu_conv{i}")
    gates = (_conv(g, f, params["gate"]["kernel"], params["gate"]["bias"], 1, 0,
                   f"{name}/gate") if head.gated else None)
    f = _conv(g, f, params["embed"]["kernel"], params["embed"]["bias"], 1, 0, f"{name}/embed")
    z = _region_comparison(g, f, m1, m2, name, gates)
    for i in range(len(head.dims)):
        z = g.op("Relu", [_dense(g, z, params[f"fc{i}"], f"{name}/fc{i}")], f"{name}/relu{i}")
    return z


def _roi_pixels(g: _Graph, x: str, head, params: dict, name: str) -> str:
    """``heads.RoIPixelBranch`` on the NHWC crops ``x`` (R, s, s, 3) -> NHWC (R, g, g,
    widths[-1]): 3x3 convs (pad 1) + ReLU, the first at stride 1, the others at stride 2."""
    f = _nhwc_to_nchw(g, x, f"{name}/nchw")
    for i in range(len(head.widths)):
        p = params[f"conv{i}"]
        f = g.op("Relu", [_conv(g, f, p["kernel"], p["bias"], 1 if i == 0 else 2, 1,
                                f"{name}/conv{i}")], f"{name}/relu_conv{i}")
    return _nchw_to_nhwc(g, f, f"{name}/nhwc")


def _mask_channels(g: _Graph, x: str, first: int, name: str, count: int = 2) -> tuple[str, ...]:
    """NCHW ``x`` -> its channels ``first`` .. ``first + count - 1``, each (P, 1, s, s) (the
    masks: o1's, then o2's; or the three region gates)."""
    c_axis = g.ints([1], f"{name}/channel_axis")
    return tuple(g.op("Slice", [x, g.ints([first + i], f"{name}/m{first + i}_start"),
                                g.ints([first + i + 1], f"{name}/m{first + i}_end"), c_axis],
                      f"{name}/m{first + i}") for i in range(count))


def _region_comparison(g: _Graph, f: str, m1: str, m2: str, name: str,
                       gates: str | None = None) -> str:
    """``heads.region_comparison`` in NCHW: f (P, E, s, s), m1, m2 (P, 1, s, s) -> (P, 7E), or
    with ``gates`` (P, 3, s, s) -> (P, 7E + 4). Each region mean is
    ``ReduceSum(v * w, (2, 3)) / (ReduceSum(w, (2, 3)) + 1e-3)``."""
    one = g.const(1.0, f"{name}/one")
    eps = g.const(1e-3, f"{name}/eps")
    axes = g.ints([2, 3], f"{name}/hw_axes")

    def region_mean(v, w, tag):
        num = g.op("ReduceSum", [g.op("Mul", [v, w], f"{name}/{tag}/fw"), axes],
                   f"{name}/{tag}/num", keepdims=0)
        den = g.op("Add", [g.op("ReduceSum", [w, axes], f"{name}/{tag}/wsum", keepdims=0), eps],
                   f"{name}/{tag}/den")
        return g.op("Div", [num, den], f"{name}/{tag}/mean")

    regions = [g.op("Mul", [m1, m2], f"{name}/w_overlap"),
               g.op("Mul", [m1, g.op("Sub", [one, m2], f"{name}/not_m2")], f"{name}/w_o1"),
               g.op("Mul", [m2, g.op("Sub", [one, m1], f"{name}/not_m1")], f"{name}/w_o2")]
    weights = regions
    if gates is not None:
        gate = _mask_channels(g, gates, 0, f"{name}/gates", count=3)
        weights = [g.op("Mul", [r, g.op("Sigmoid", [k], f"{name}/gate{i}/sigmoid")],
                        f"{name}/gate{i}/w")
                   for i, (r, k) in enumerate(zip(regions, gate, strict=True))]
    fi, f1, f2 = (region_mean(f, w, tag)
                  for w, tag in zip(weights, ("overlap", "o1", "o2"), strict=True))
    d1 = g.op("Sub", [fi, f1], f"{name}/d1")
    d2 = g.op("Sub", [fi, f2], f"{name}/d2")
    out = [d1, d2, g.op("Mul", [d1, d1], f"{name}/d1_sq"), g.op("Mul", [d2, d2], f"{name}/d2_sq"),
           fi, f1, f2]
    if gates is not None:
        cell = g.ints([0, -1, 1, 1], f"{name}/cell_shape")
        c_axis = g.ints([1], f"{name}/sum_channels")

        def cell_distance(fk, tag):
            diff = g.op("Sub", [f, g.op("Reshape", [fk, cell], f"{name}/{tag}/cell")],
                        f"{name}/{tag}/diff")
            return g.op("ReduceSum", [g.op("Mul", [diff, diff], f"{name}/{tag}/sq"), c_axis],
                        f"{name}/{tag}/dist", keepdims=1)

        c1, c2 = cell_distance(f1, "cell_o1"), cell_distance(f2, "cell_o2")
        p1 = g.op("Sigmoid", [g.op("Sub", [c2, c1], f"{name}/cell_margin")], f"{name}/cell_p1")
        out += [region_mean(p1, weights[0], "p1_gated"), region_mean(p1, regions[0], "p1"),
                region_mean(g.op("Concat", [c1, c2], f"{name}/cell_dists", axis=1), weights[0],
                            "dists")]
    return g.op("Concat", out, f"{name}/concat", axis=1)


def _region_stats(g: _Graph, pooled: str, masks: str, head, params: dict, name: str) -> str:
    """``heads.RegionStatsBranch`` on the NHWC union RoIs ``pooled`` (P, g, g, C4) and
    ``masks`` (P, g, g, 2) -> (P, dims[-1]): 1x1 ``embed`` conv (and with ``head.gated`` the
    1x1 ``gate`` conv), ``_region_comparison``, Gemm + Relu per width of ``head.dims``."""
    x = _nhwc_to_nchw(g, pooled, f"{name}/nchw")
    gates = (_conv(g, x, params["gate"]["kernel"], params["gate"]["bias"], 1, 0, f"{name}/gate")
             if head.gated else None)
    f = _conv(g, x, params["embed"]["kernel"], params["embed"]["bias"], 1, 0, f"{name}/embed")
    m = _nhwc_to_nchw(g, masks, f"{name}/masks_nchw")
    m1, m2 = _mask_channels(g, m, 0, name)
    z = _region_comparison(g, f, m1, m2, name, gates)
    for i in range(len(head.dims)):
        z = g.op("Relu", [_dense(g, z, params[f"fc{i}"], f"{name}/fc{i}")], f"{name}/relu{i}")
    return z


def _nhwc_to_nchw(g: _Graph, x: str, name: str) -> str:
    return g.op("Transpose", [x], name, perm=[0, 3, 1, 2])


def _nchw_to_nhwc(g: _Graph, x: str, name: str) -> str:
    return g.op("Transpose", [x], name, perm=[0, 2, 3, 1])


def _value_info(name: str, shape, elem=None):
    from onnx import TensorProto, helper

    return helper.make_tensor_value_info(name, TensorProto.FLOAT if elem is None else elem,
                                         list(shape))


def _split_vars(variables) -> tuple[dict, dict]:
    import jax

    v = jax.device_get(variables)
    return v["params"], v.get("frozen", {})


def _bound(model, variables):
    return model.bind(variables)


# --------------------------------------------------------------------------- the three graphs
def build_backbone_rpn(model, variables):
    """``image`` (N, Hc, Wc, 3) RGB 0..255 -> ``features``, ``rpn_logits``, ``rpn_deltas``
    (and ``stem_features`` with the pixel branch on the stem)."""
    from mtgrasp_jax.model.network import uses_stem_pixels
    from mtgrasp_jax.model.resnet import (
        arch_spec,
        feature_size,
        layer_strides,
        pixel_normalisation,
        stem_size,
    )

    m = _bound(model, variables)
    params, frozen = _split_vars(variables)
    bb = m.backbone
    hc, wc = model.canvas
    kind, sizes, width = arch_spec(bb.depth, bb.stage_sizes, bb.base_width)
    pbb, fbb = params["backbone"], frozen.get("backbone", {})
    g = _Graph("backbone_rpn")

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
    x = _nhwc_to_nchw(g, x, "norm/nchw")

    s1x1 = bb.style == "caffe"
    x = _conv_norm(g, x, pbb["stem"], fbb.get("stem", {}), "conv1", "bn1", bb.norm, 2, True,
                   "backbone/stem")
    ph, pw = ((v + 2 * 3 - 7) // 2 + 1 for v in (hc, wc))
    x = _max_pool_3x3_s2(g, x, ph, pw, bb.stem_pool, "backbone/stem/pool")
    extra = []
    if uses_stem_pixels(model.cfg):
        stem = g.op("Transpose", [x], "stem_features", perm=[0, 2, 3, 1])
        extra.append(_value_info(stem, ["N", stem_size(hc, bb.stem_pool),
                                        stem_size(wc, bb.stem_pool), _pixel_channels(model)]))
    stride_c4 = bb.feature_stride
    for i, stride in enumerate(layer_strides(stride_c4)):
        name = f"layer{i + 1}"
        x = _stage(g, x, kind, pbb[name], fbb.get(name, {}), sizes[i], stride, s1x1, bb.norm,
                   f"backbone/{name}")
    features = g.op("Transpose", [x], "features", perm=[0, 2, 3, 1])

    rpn = params["rpn"]
    a = m.rpn.num_anchors
    y = _conv(g, x, rpn["conv"]["kernel"], rpn["conv"]["bias"], 1, 1, "rpn/conv")
    y = g.op("Relu", [y], "rpn/relu")
    cls = _conv(g, y, rpn["cls"]["kernel"], rpn["cls"]["bias"], 1, 0, "rpn/cls")
    box = _conv(g, y, rpn["box"]["kernel"], rpn["box"]["bias"], 1, 0, "rpn/box")
    h, w = (feature_size(v, bb.stem_pool, stride_c4) for v in (hc, wc))
    logits = g.op("Reshape", [_nchw_to_nhwc(g, cls, "rpn/cls_nhwc"),
                              g.ints([0, h * w * a], "rpn/cls_shape")], "rpn_logits")
    deltas = g.op("Reshape", [_nchw_to_nhwc(g, box, "rpn/box_nhwc"),
                              g.ints([0, h * w * a, 4], "rpn/box_shape")], "rpn_deltas")
    c4 = width * 4 * (4 if kind == "bottleneck" else 1)
    return g.model(
        [_value_info("image", ["N", hc, wc, 3])],
        [_value_info(features, ["N", h, w, c4]), _value_info(logits, ["N", h * w * a]),
         _value_info(deltas, ["N", h * w * a, 4])] + extra,
        doc="MultiTaskNet.extract + rpn: RGB 0..255 canvas -> C4 features (NHWC), RPN logits "
            "and deltas ordered (y, x, a)" + (" and the stem's output (NHWC)" if extra else "")
            + ".")


def _pixel_channels(model) -> int:
    """Cp, the channels the pixel branch pools (3 RGB, or the stem's width); 0 without it."""
    from mtgrasp_jax.model.network import stem_channels, uses_stem_pixels

    if not int(model.cfg.relation.get("pixel_size", 0)):
        return 0
    return stem_channels(model.cfg.backbone) if uses_stem_pixels(model.cfg) else 3


def _c4_c5(model) -> tuple[int, int]:
    """(C4, C5) as the network builds them (``model.network.backbone_channels``)."""
    from mtgrasp_jax.model.network import backbone_channels

    return backbone_channels(model.cfg.backbone)


def build_object_grasp_heads(model, variables):
    """``pooled`` (R, g, g, C4) [, ``pooled_context`` (R, g, g, C4) with
    ``roi.context_scale``] -> ``cls_logits``, ``box_deltas``, ``grasp_deltas``,
    ``grasp_logits``; the object branch is ``obj_conv5`` + spatial mean or ``obj_mlp``
    (``roi.head``; with context, on the channel concatenation of the two)."""
    from mtgrasp_jax.model.network import roi_head_kind

    m = _bound(model, variables)
    params, frozen = _split_vars(variables)
    gs = int(model.cfg.roi.pool_size)
    c4, _ = _c4_c5(model)
    nc = model.num_classes
    k = m.grasp_head.k
    g = _Graph("object_grasp_heads")
    x = _nhwc_to_nchw(g, "pooled", "pooled_nchw")
    context = bool(model.cfg.roi.get("context_scale", 0.0))
    pixel_size = int(model.cfg.roi.get("pixel_size", 0))

    kind = roi_head_kind(model.cfg.roi)
    if kind == "conv5":
        y = _conv5(g, x, m.obj_conv5, params["obj_conv5"], frozen.get("obj_conv5", {}),
                   "obj_conv5")
        y = _spatial_mean(g, y, "object_head/mean")
    else:  # object_outputs: concat([pooled, pooled_context, pixel branch]) on the channels
        parts, channels = ["pooled"], c4
        if context:
            parts.append("pooled_context")
            channels += c4
        if pixel_size:
            parts.append(_roi_pixels(g, "roi_pixels", m.obj_pixels, params["obj_pixels"],
                                     "obj_pixels"))
            channels += int(m.obj_pixels.widths[-1])
        xc = (parts[0] if len(parts) == 1
              else g.op("Concat", parts, "pooled_with_extras", axis=3))
        y = _roi_mlp(g, xc, channels, gs, m.obj_mlp, params["obj_mlp"], "obj_mlp")
    ph = params["object_head"]
    cls = g.op("Identity", [_dense(g, y, ph["cls"], "object_head/cls")], "cls_logits")
    box = g.op("Reshape", [_dense(g, y, ph["box"], "object_head/box"),
                           g.ints([0, nc, 4], "object_head/box_shape")], "box_deltas")

    pg = params["grasp_head"]
    z = x
    for i in range(m.grasp_head.num_blocks):
        p, name = pg[f"block{i}"], f"grasp_head/block{i}"
        t = g.op("Relu", [_conv(g, z, p["conv1"]["kernel"], p["conv1"]["bias"], 1, 0,
                                f"{name}/conv1")], f"{name}/relu1")
        t = g.op("Relu", [_conv(g, t, p["conv2"]["kernel"], p["conv2"]["bias"], 1, 1,
                                f"{name}/conv2")], f"{name}/relu2")
        t = _conv(g, t, p["conv3"]["kernel"], p["conv3"]["bias"], 1, 0, f"{name}/conv3")
        z = g.op("Relu", [g.op("Add", [z, t], f"{name}/residual")], f"{name}/out")
    reg = _conv(g, z, pg["reg"]["kernel"], pg["reg"]["bias"], 1, 1, "grasp_head/reg")
    gcl = _conv(g, z, pg["cls"]["kernel"], pg["cls"]["bias"], 1, 1, "grasp_head/cls")
    n = gs * gs * k
    gd = g.op("Reshape", [_nchw_to_nhwc(g, reg, "grasp_head/reg_nhwc"),
                          g.ints([0, n, 5], "grasp_head/reg_shape")], "grasp_deltas")
    gl = g.op("Reshape", [_nchw_to_nhwc(g, gcl, "grasp_head/cls_nhwc"),
                          g.ints([0, n, 2], "grasp_head/cls_shape")], "grasp_logits")
    inputs = [_value_info("pooled", ["R", gs, gs, c4])]
    if context:
        inputs.append(_value_info("pooled_context", ["R", gs, gs, c4]))
    if pixel_size:
        inputs.append(_value_info("roi_pixels", ["R", pixel_size, pixel_size, 3]))
    assert [i.name for i in inputs] == list(heads_input_names(model))
    return g.model(
        inputs,
        [_value_info(cls, ["R", nc]), _value_info(box, ["R", nc, 4]),
         _value_info(gd, ["R", n, 5]), _value_info(gl, ["R", n, 2])],
        doc=f"object_head(roi_vectors('obj', pooled)) (obj_{kind}) and grasp_head(pooled) on "
            "RoIAligned C4 features.")


def build_relation_head(model, variables):
    """``pooled_objects`` (D, g, g, C4), ``pooled_unions`` (P, g, g, C4), ``first``,
    ``second`` (P,) int64 [, ``union_masks`` (P, g, g, 2) with ``relation.box_masks`` or
    ``relation.region_stats``]
    [, ``pair_pixels`` (P, s, s, 5) with ``relation.pixel_size = s > 0``] ->
    ``relation_logits`` (P, 3). Branches: conv5 + spatial mean or ``RoIMLP``
    (``relation.head``), and the pixel branch (``heads.PairPixelBranch``), whose vector is
    concatenated after the union branch's."""
    from onnx import TensorProto

    from mtgrasp_jax.labels import NUM_RELATIONS
    from mtgrasp_jax.model.network import roi_head_kind

    m = _bound(model, variables)
    params, frozen = _split_vars(variables)
    gs = int(model.cfg.roi.pool_size)
    c4, _ = _c4_c5(model)
    kind = roi_head_kind(model.cfg.relation)
    masks = bool(model.cfg.relation.get("box_masks", False))
    region = bool(model.cfg.relation.get("region_stats", False))
    s = int(model.cfg.relation.get("pixel_size", 0))
    g = _Graph("relation_head")
    if kind == "conv5":
        xo = _nhwc_to_nchw(g, "pooled_objects", "objects_nchw")
        xu = _nhwc_to_nchw(g, "pooled_unions", "unions_nchw")
        if masks:  # add_box_masks: pooled_u + rel_mask_proj(masks), a 1x1 conv
            p = params["rel_mask_proj"]
            proj = _conv(g, _nhwc_to_nchw(g, "union_masks", "masks_nchw"), p["kernel"],
                         p["bias"], 1, 0, "rel_mask_proj")
            xu = g.op("Add", [xu, proj], "unions_masked")
    else:
        xo, xu, cu = "pooled_objects", "pooled_unions", c4
        if masks:  # add_box_masks: the masks are two extra channels (NHWC, last axis)
            xu = g.op("Concat", [xu, "union_masks"], "unions_masked", axis=3)
            cu = c4 + 2
    feats = []
    for suffix, x, idx in (("o1", xo, "first"), ("o2", xo, "second"), ("union", xu, None)):
        branch = f"rel_{kind}_{suffix}"
        if kind == "conv5":
            y = _conv5(g, x, getattr(m, branch), params[branch], frozen.get(branch, {}), branch)
            y = _spatial_mean(g, y, f"{branch}/mean")
        else:
            y = _roi_mlp(g, x, cu if idx is None else c4, gs, getattr(m, branch),
                         params[branch], branch)
        if idx is not None:
            y = g.op("Gather", [y, idx], f"{branch}/gather", axis=0)
        feats.append(y)
    if region:  # relation_outputs: fu = concat([fu, region, fp]), on the raw union RoIs
        feats.append(_region_stats(g, "pooled_unions", "union_masks", m.rel_region,
                                   params["rel_region"], "rel_region"))
    if s > 0:  # relation_outputs: fu = concat([fu, region, fp]), so fp comes last
        feats.append(_pair_pixels(g, "pair_pixels", _pixel_channels(model) + 2, m.rel_pixels,
                                  params["rel_pixels"], "rel_pixels"))
    x = g.op("Concat", feats, "relation_head/concat", axis=1)
    pr = params["relation_head"]
    for i in range(len(m.relation_head.hidden)):
        x = g.op("Relu", [_dense(g, x, pr[f"fc{i}"], f"relation_head/fc{i}")],
                 f"relation_head/relu{i}")
    out = g.op("Identity", [_dense(g, x, pr["cls"], "relation_head/cls")], "relation_logits")
    inputs = [_value_info("pooled_objects", ["D", gs, gs, c4]),
              _value_info("pooled_unions", ["P", gs, gs, c4]),
              _value_info("first", ["P"], TensorProto.INT64),
              _value_info("second", ["P"], TensorProto.INT64)]
    if masks or region:
        inputs.append(_value_info("union_masks", ["P", gs, gs, 2]))
    if s > 0:
        inputs.append(_value_info("pair_pixels", ["P", s, s, _pixel_channels(model) + 2]))
    assert [i.name for i in inputs] == list(relation_input_names(model))
    return g.model(
        inputs, [_value_info(out, ["P", NUM_RELATIONS])],
        doc=f"OP2L relation head: o1 / o2 {kind} branches per object gathered by first / "
            "second, union branch per pair" + (" (with the o1 / o2 box masks)" if masks else "")
            + (", region statistics per pair (union RoI + masks)" if region else "")
            + (", pixel branch per pair (union crop + masks)" if s > 0 else "")
            + ", concat, MLP.")


def build_dedup_head(model, variables):
    """``dedup_head.onnx`` (``model.dedup`` only): ``pooled_detections`` (K, g, g, C4),
    ``pair_geometry`` (P, G) float32 (``model.dedup.pair_geometry`` rows of the pairs),
    ``first``, ``second`` (P,) int64 -> ``duplicate_logits`` (P,): ``model.dedup.DuplicateHead``
    with its per-detection Dense run once per detection and gathered by ``first`` /
    ``second``."""
    from onnx import TensorProto

    from mtgrasp_jax.model.dedup import NUM_GEOMETRY

    m = _bound(model, variables)
    params, _ = _split_vars(variables)
    p = params["dedup_head"]
    gs = int(model.cfg.roi.pool_size)
    c4, _ = _c4_c5(model)
    geo = NUM_GEOMETRY + 2 * model.num_classes
    g = _Graph("dedup_head")
    x = g.op("Reshape", ["pooled_detections", g.ints([-1, gs * gs * c4], "dedup/flat_shape")],
             "dedup/flat")
    v = g.op("Relu", [_dense(g, x, p["obj"], "dedup/obj")], "dedup/obj_relu")
    vi = g.op("Gather", [v, "first"], "dedup/first", axis=0)
    vj = g.op("Gather", [v, "second"], "dedup/second", axis=0)
    z = g.op("Concat", [vi, vj, "pair_geometry"], "dedup/concat", axis=1)
    for i in range(len(m.dedup_head.dims)):
        z = g.op("Relu", [_dense(g, z, p[f"fc{i}"], f"dedup/fc{i}")], f"dedup/relu{i}")
    logit = _dense(g, z, p["out"], "dedup/out")
    out = g.op("Reshape", [logit, g.ints([-1], "dedup/out_shape")], "duplicate_logits")
    inputs = [_value_info("pooled_detections", ["K", gs, gs, c4]),
              _value_info("pair_geometry", ["P", geo]),
              _value_info("first", ["P"], TensorProto.INT64),
              _value_info("second", ["P"], TensorProto.INT64)]
    return g.model(inputs, [_value_info(out, ["P"])],
                   doc="model.dedup: per-detection Dense + ReLU, gathered per pair, concat with "
                       "the pair geometry, MLP -> a logit of 'second duplicates first'.")


_BUILDERS = {"backbone_rpn": build_backbone_rpn, "object_grasp_heads": build_object_grasp_heads,
             "relation_head": build_relation_head}


def model_names(model) -> tuple[str, ...]:
    """The graphs exported for ``model``: ``MODEL_NAMES``, + ``dedup_head`` with
    ``model.dedup``."""
    from mtgrasp_jax.model.network import dedup_config

    return MODEL_NAMES + (("dedup_head",) if dedup_config(model.cfg) is not None else ())


def build_models(model, variables, check: bool = True) -> dict:
    """The ``onnx.ModelProto`` of :func:`model_names` (see the module docstring), validated by
    onnx.checker."""
    import onnx

    builders = dict(_BUILDERS, dedup_head=build_dedup_head)
    out = {}
    for name in model_names(model):
        proto = builders[name](model, variables)
        if check:
            onnx.checker.check_model(proto, full_check=True)
        out[name] = proto
    return out


# --------------------------------------------------------------------------- reference / checks
def heads_input_names(model) -> tuple[str, ...]:
    """The inputs of ``object_grasp_heads.onnx``, in order (``pooled_context`` only with
    ``roi.context_scale > 0``, ``roi_pixels`` only with ``roi.pixel_size > 0``)."""
    ctx = ("pooled_context",) if model.cfg.roi.get("context_scale", 0.0) else ()
    pix = ("roi_pixels",) if model.cfg.roi.get("pixel_size", 0) else ()
    return ("pooled",) + ctx + pix


def relation_input_names(model) -> tuple[str, ...]:
    """The inputs of ``relation_head.onnx``, in order (``union_masks`` with box masks or
    region statistics only, ``pair_pixels`` with the pixel branch only)."""
    rel = model.cfg.relation
    names = ("pooled_objects", "pooled_unions", "first", "second")
    with_masks = rel.get("box_masks", False) or rel.get("region_stats", False)
    names += ("union_masks",) if with_masks else ()
    return names + (("pair_pixels",) if rel.get("pixel_size", 0) else ())


def jax_reference(model, variables, name: str, feeds: dict) -> dict:
    """The Flax model's outputs for the inputs of ONNX graph ``name`` (dict of NumPy arrays)."""
    import jax
    import jax.numpy as jnp

    from mtgrasp_jax.model.network import uses_stem_pixels

    def backbone_rpn(m, image):
        f, pixels = m.extract_with_pixels(image)
        logits, deltas = m.rpn(f)
        out = dict(features=f.astype(jnp.float32), rpn_logits=logits, rpn_deltas=deltas)
        if uses_stem_pixels(model.cfg):
            out["stem_features"] = pixels.astype(jnp.float32)
        return out

    def heads(m, pooled, pooled_context=None, roi_pixels=None):
        x = pooled if pooled_context is None else jnp.concatenate([pooled, pooled_context], -1)
        if roi_pixels is not None:  # as object_outputs: after the pooled RoI (and context)
            x = jnp.concatenate([x, m.obj_pixels(roi_pixels)], -1)
        cls, box = m.object_head(m.roi_vectors("obj", x))
        gd, gl = m.grasp_head(pooled)
        return dict(cls_logits=cls, box_deltas=box, grasp_deltas=gd, grasp_logits=gl)

    def relation(m, pooled_objects, pooled_unions, first, second, union_masks=None,
                 pair_pixels=None):
        f1 = m.roi_vectors("rel_o1", pooled_objects)[first]
        f2 = m.roi_vectors("rel_o2", pooled_objects)[second]
        region = None
        if m.cfg.relation.get("region_stats", False):
            region = m.rel_region(pooled_unions, union_masks)
        if m.cfg.relation.get("box_masks", False):
            pooled_unions = m.union_input_with_masks(pooled_unions, union_masks)
        fu = m.roi_vectors("rel_union", pooled_unions)
        if region is not None:
            fu = jnp.concatenate([fu, region], axis=-1)
        if pair_pixels is not None:  # as relation_outputs: after the union branch's vector
            fu = jnp.concatenate([fu, m.rel_pixels(pair_pixels)], axis=-1)
        return dict(relation_logits=m.relation_head(f1, f2, fu))

    def dedup(m, pooled_detections, pair_geometry, first, second):
        # DuplicateHead on (1, K, K, G) with the P pairs' rows in place, read back per pair.
        k = pooled_detections.shape[0]
        geo = jnp.zeros((1, k, k, pair_geometry.shape[-1])).at[0, first, second].set(
            pair_geometry)
        logits = m.dedup_head(pooled_detections[None], geo)
        return dict(duplicate_logits=logits[0, first, second])

    fns = {"backbone_rpn": (backbone_rpn, ("image",)),
           "object_grasp_heads": (heads, heads_input_names(model)),
           "relation_head": (relation, relation_input_names(model)),
           "dedup_head": (dedup, ("pooled_detections", "pair_geometry", "first", "second"))}
    fn, names = fns[name]
    kwargs = {k: jnp.asarray(feeds[k]) for k in names}  # by name: the optional inputs vary
    out = jax.jit(lambda v, kw: model.apply(v, method=fn, **kw))(variables, kwargs)
    return {k: np.asarray(v) for k, v in jax.device_get(out).items()}


def max_relative_difference(got: np.ndarray, want: np.ndarray) -> float:
    """max |got - want| / max(max |want|, 1e-6): the error relative to the output's scale."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if got.shape != want.shape:
        raise ValueError(f"shape {got.shape} != {want.shape}")
    if want.size == 0:
        return 0.0
    return float(np.max(np.abs(got - want)) / max(float(np.max(np.abs(want))), 1e-6))


def random_feeds(model, name: str, rng: np.random.Generator, r: int = 3, d: int = 3) -> dict:
    """Random inputs of graph ``name`` (a canvas in 0..255; pooled features ReLU-like; box
    masks uniform in [0, 1]; pixel crops N(0, 1), like a normalised image, with the coverage
    masks of two random overlapping boxes in their union box)."""
    from mtgrasp_jax.geometry.boxes import box_coverage_grid, union_box
    from mtgrasp_jax.model.network import ordered_pairs

    gs = int(model.cfg.roi.pool_size)
    c4, _ = _c4_c5(model)

    def pooled(n):
        return np.maximum(rng.normal(0.0, 1.0, (n, gs, gs, c4)), 0.0).astype(np.float32)

    if name == "backbone_rpn":
        hc, wc = model.canvas
        return {"image": rng.uniform(0, 255, (1, hc, wc, 3)).astype(np.float32)}
    if name == "object_grasp_heads":
        feeds = {k: pooled(r) for k in heads_input_names(model) if k != "roi_pixels"}
        if "roi_pixels" in heads_input_names(model):  # like a normalised image
            s = int(model.cfg.roi.pixel_size)
            feeds["roi_pixels"] = rng.normal(0.0, 1.0, (r, s, s, 3)).astype(np.float32)
        return feeds
    if name == "dedup_head":  # the pairs i < j of d detections, their real geometry
        from mtgrasp_jax.model.dedup import pair_geometry

        first, second = np.triu_indices(d, 1)
        xy = rng.uniform(0, 60, (1, d, 2))
        boxes = np.concatenate([xy, xy + rng.uniform(10, 50, (1, d, 2))], -1)
        geo = pair_geometry(boxes, rng.uniform(0.3, 1, (1, d)),
                            rng.integers(1, model.num_classes, (1, d)), model.num_classes, xp=np)
        return {"pooled_detections": pooled(d), "pair_geometry": geo[0, first, second],
                "first": first.astype(np.int64), "second": second.astype(np.int64)}
    first, second = ordered_pairs(d)
    feeds = {"pooled_objects": pooled(d), "pooled_unions": pooled(len(first)),
             "first": first.astype(np.int64), "second": second.astype(np.int64)}
    if "union_masks" in relation_input_names(model):
        feeds["union_masks"] = rng.uniform(0, 1, (len(first), gs, gs, 2)).astype(np.float32)
    if "pair_pixels" in relation_input_names(model):
        p, s = len(first), int(model.cfg.relation.pixel_size)
        xy = rng.uniform(0, 40, (p, 2, 2))
        b = np.concatenate([xy, xy + rng.uniform(10, 40, (p, 2, 2))], -1)  # (P, 2, 4)
        b1, b2 = b[:, 0], b[:, 1]
        u = union_box(b1, b2, xp=np)
        masks = np.stack([box_coverage_grid(b1, u, s, xp=np),
                          box_coverage_grid(b2, u, s, xp=np)], axis=-1)
        crops = rng.normal(0.0, 1.0, (p, s, s, _pixel_channels(model)))
        feeds["pair_pixels"] = np.concatenate([crops, masks], -1).astype(np.float32)
    return feeds


def onnxruntime_session(proto):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(proto.SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])


def compare_with_onnxruntime(model, variables, protos: dict, feeds: dict | None = None,
                             seed: int = 0) -> dict:
    """Run each graph in onnxruntime and in JAX on the same (random unless given) inputs.

    Returns ``{graph: {output: max relative difference}}`` (:func:`max_relative_difference`).
    """
    rng = np.random.default_rng(seed)
    result = {}
    for name, proto in protos.items():
        f = (feeds or {}).get(name) or random_feeds(model, name, rng)
        sess = onnxruntime_session(proto)
        names = [o.name for o in sess.get_outputs()]
        got = dict(zip(names, sess.run(names, f), strict=True))
        want = jax_reference(model, variables, name, f)
        result[name] = {k: max_relative_difference(got[k], want[k]) for k in names}
    return result


# --------------------------------------------------------------------------- writing
def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _io_spec(values) -> dict:
    from onnx import TensorProto

    out = {}
    for v in values:
        t = v.type.tensor_type
        out[v.name] = {"shape": [d.dim_param or d.dim_value for d in t.shape.dim],
                       "dtype": TensorProto.DataType.Name(t.elem_type).lower()}
    return out


def metadata(config, model, protos: dict, class_names) -> dict:
    from mtgrasp_jax.labels import RELATION_NAMES
    from mtgrasp_jax.model.network import (
        STEM_STRIDE,
        feature_stride,
        pixel_source,
        roi_head_kind,
    )

    c = model.cfg
    bb = c.backbone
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
        "feature_stride": feature_stride(bb),
        "rpn": {"base_size": c.rpn.base_size, "scales": list(c.rpn.scales),
                "ratios": list(c.rpn.ratios), "num_anchors": len(c.rpn.scales) * len(c.rpn.ratios),
                "pre_nms": c.rpn.pre_nms_test, "post_nms": c.rpn.post_nms_test,
                "nms_iou": c.rpn.nms_iou, "min_size": c.rpn.min_size},
        "roi": {"pool_size": c.roi.pool_size, "spatial_scale": 1.0 / feature_stride(bb),
                "sampling_ratio": c.roi.sampling_ratio, "aligned": bool(c.roi.aligned),
                "box_stds": list(c.roi.box_stds), "head": roi_head_kind(c.roi),
                "context_scale": float(c.roi.get("context_scale", 0.0)),
                # the object head's pixel branch (off at 0): its crop size and conv widths
                "pixel_size": int(c.roi.get("pixel_size", 0)),
                "pixel_widths": list(c.roi.get("pixel_widths", ())),
                "pixel_roi_align": {"spatial_scale": 1.0, "sampling_ratio": 2,
                                    "aligned": True}},
        "test": {"nms_iou": c.test.nms_iou, "score_threshold": c.test.score_threshold,
                 "max_detections": c.test.max_detections,
                 "refine_boxes": bool(c.test.get("refine_boxes", False)),
                 "tta_views": int(c.test.get("tta_views", 1))},
        "grasp": {"k": c.grasp.k, "anchor_size": c.grasp.anchor_size, "std": c.grasp.std,
                  "top_n": c.grasp.top_n},
        "relation": {"max_objects": c.relation.max_objects,
                     "score_threshold": c.relation.score_threshold,
                     "head": roi_head_kind(c.relation),
                     "box_masks": bool(c.relation.get("box_masks", False)),
                     "region_stats": bool(c.relation.get("region_stats", False)),
                     # the pixel and region branches' learned region weights (heads.py)
                     "gated_regions": bool(c.relation.get("gated_regions", False)),
                     # the pixel branch (off at 0): its input crop size s and its layers
                     "pixel_size": int(c.relation.get("pixel_size", 0)),
                     "pixel_widths": list(c.relation.get("pixel_widths", ())),
                     "pixel_embed": c.relation.get("pixel_embed", None),
                     "pixel_dims": list(c.relation.get("pixel_dims", ())),
                     "pixel_source": pixel_source(c),
                     "pixel_roi_align": {"spatial_scale": (1.0 / STEM_STRIDE
                                                           if pixel_source(c) == "stem" else 1.0),
                                         "sampling_ratio": 2, "aligned": True}},
        "dedup": _dedup_metadata(c),
        "relation_ids": {name: i for i, name in enumerate(RELATION_NAMES)},
        "models": {name: {"file": f"{name}.onnx", "inputs": _io_spec(p.graph.input),
                          "outputs": _io_spec(p.graph.output)}
                   for name, p in protos.items()},
    }


def _dedup_metadata(c) -> dict:
    """``metadata.json`` ``dedup``: off, or what step 4b of the recipe needs."""
    from mtgrasp_jax.model.dedup import NUM_GEOMETRY
    from mtgrasp_jax.model.network import dedup_config

    dd = dedup_config(c)
    if dd is None:
        return {"enabled": False}
    return {"enabled": True, "max_detections": int(dd.max_detections),
            "score_threshold": float(dd.score_threshold), "num_geometry": NUM_GEOMETRY}


def export_onnx(config, model, variables, out, extra: dict | None = None,
                class_names=None, verify: bool = False) -> dict:
    """Build, check and write the graphs (:func:`model_names`) and ``metadata.json`` into
    folder ``out``.

    ``verify``: first run onnxruntime against JAX on random inputs
    (:func:`compare_with_onnxruntime`) and store the differences in the metadata under
    ``max_relative_difference``. Returns the metadata.
    """
    from mtgrasp_jax.data.sources import class_list
    from mtgrasp_jax.model.network import mask_config, semantic_config, sigmoid_classes

    c = model.cfg
    for option, on in (("model.mask (the object mask head)", mask_config(c) is not None),
                       ("model.semantic (the semantic head)", semantic_config(c) is not None),
                       ("roi.cls_loss = \"sigmoid\" (one-vs-rest class scores)",
                        sigmoid_classes(c))):
        if on:
            raise ValueError(f"ONNX export: {option} is not in the ONNX graphs yet; export "
                             "the whole predict with jax.export instead (export.py, "
                             "`python -m mtgrasp_jax.export`)")
    protos = build_models(model, variables)
    meta = metadata(config, model, protos, class_names or class_list(config))
    meta.update(extra or {})
    if verify:
        meta["max_relative_difference"] = compare_with_onnxruntime(model, variables, protos)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name, proto in protos.items():
        _write_atomic(out / f"{name}.onnx", proto.SerializeToString())
    _write_atomic(out / "metadata.json", json.dumps(meta, indent=2).encode())
    return meta


def export_workdir(workdir, out, step: int | None = None, verify: bool = False) -> dict:
    """Export the (latest or given) checkpoint of a training workdir to folder ``out``."""
    from mtgrasp_jax.inference import Predictor

    t0 = time.perf_counter()
    p = Predictor.from_workdir(workdir, step=step)
    meta = export_onnx(p.config, p.model, p.variables, out,
                       extra={"checkpoint": str(Path(workdir).absolute()),
                              "step": "latest" if step is None else int(step)},
                       class_names=p.class_names, verify=verify)
    meta["export_seconds"] = time.perf_counter() - t0
    return meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True, help="training workdir")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    ap.add_argument("--verify", action="store_true",
                    help="also run onnxruntime against JAX on random inputs; the max relative "
                         "differences are printed and stored in metadata.json")
    a = ap.parse_args(argv)
    try:
        meta = export_workdir(a.ckpt, a.out, a.step, verify=a.verify)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    size = sum((Path(a.out) / f"{n}.onnx").stat().st_size for n in meta["models"]) / 2**20
    print(f"exported {a.ckpt} -> {a.out} ({size:.1f} MiB, {meta['export_seconds']:.1f}s, "
          f"opset {OPSET})")
    for name, diffs in meta.get("max_relative_difference", {}).items():
        print(f"  {name}: " + ", ".join(f"{k} {v:.2e}" for k, v in diffs.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
