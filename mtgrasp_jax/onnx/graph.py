"""The ONNX graph builder and the op helpers the per-part graphs are made of.

:class:`Graph` collects nodes and initializers under unique names; the helpers write the
network's layers as ONNX ops on NCHW tensors (the graphs transpose at their NHWC inputs and
outputs): convolutions with the norm folded in or decomposed (FrozenBatchNorm, GroupNorm), the
ResNet blocks and stages, the stem's max pool, the conv5 RoI head, dense layers and the "mlp"
RoI head. ``docs/onnx.md`` describes the graphs they build.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

OPSET = 17
IR_VERSION = 8
GN_EPS = 1e-6  # flax.linen.GroupNorm's default epsilon (layers/resnet._GroupNorm keeps it)


class Graph:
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
        return helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                                 producer_name="mtgrasp_jax", ir_version=IR_VERSION,
                                 doc_string=doc)


def f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


def value_info(name: str, shape, elem=None):
    """A graph input / output: float32 unless ``elem`` (an ``onnx.TensorProto`` type)."""
    from onnx import TensorProto, helper

    return helper.make_tensor_value_info(name, TensorProto.FLOAT if elem is None else elem,
                                         list(shape))


def split_variables(variables) -> tuple[dict, dict]:
    """(params, frozen) of a Flax variable dict, on the host."""
    import jax

    v = jax.device_get(variables)
    return v["params"], v.get("frozen", {})


def nhwc_to_nchw(g: Graph, x: str, name: str) -> str:
    return g.op("Transpose", [x], name, perm=[0, 3, 1, 2])


def nchw_to_nhwc(g: Graph, x: str, name: str) -> str:
    return g.op("Transpose", [x], name, perm=[0, 2, 3, 1])


def conv(g: Graph, x: str, kernel, bias, stride: int, pad: int, name: str) -> str:
    """Conv on NCHW ``x`` with a flax HWIO kernel (and optional bias)."""
    k = f32(kernel)
    w = g.const(k.transpose(3, 2, 0, 1), f"{name}/W")  # HWIO -> OIHW
    ins = [x, w]
    if bias is not None:
        ins.append(g.const(f32(bias), f"{name}/B"))
    return g.op("Conv", ins, name, kernel_shape=[k.shape[0], k.shape[1]],
                strides=[stride, stride], pads=[pad, pad, pad, pad])


def group_norm(g: Graph, x: str, scale, bias, name: str) -> str:
    """flax GroupNorm over NCHW ``x``: per (sample, group) mean / variance over (C/G, H, W),
    decomposed (ONNX's own GroupNormalization changed its semantics at opset 21)."""
    from mtgrasp_jax.layers.resnet import groupnorm_groups

    c = int(np.shape(scale)[0])
    groups = groupnorm_groups(c)
    r = g.op("Reshape", [x, g.ints([0, groups, -1], f"{name}/group_shape")], f"{name}/grouped")
    mean = g.op("ReduceMean", [r], f"{name}/mean", axes=[2], keepdims=1)
    d = g.op("Sub", [r, mean], f"{name}/centred")
    var = g.op("ReduceMean", [g.op("Mul", [d, d], f"{name}/sq")], f"{name}/var", axes=[2],
               keepdims=1)
    std = g.op("Sqrt", [g.op("Add", [var, g.const(GN_EPS, f"{name}/eps")], f"{name}/var_eps")],
               f"{name}/std")
    n = g.op("Div", [d, std], f"{name}/normed")
    n = g.op("Reshape", [n, g.op("Shape", [x], f"{name}/shape")], f"{name}/ungrouped")
    y = g.op("Mul", [n, g.const(f32(scale).reshape(1, c, 1, 1), f"{name}/scale")],
             f"{name}/scaled")
    return g.op("Add", [y, g.const(f32(bias).reshape(1, c, 1, 1), f"{name}/bias")], name)


class Weights(NamedTuple):
    """One module's parameters and its frozen BatchNorm statistics (nested dicts by name)."""

    params: dict
    frozen: dict

    def child(self, name: str) -> Weights:
        """The submodule ``name``'s weights (no frozen statistics: an empty dict)."""
        return Weights(self.params[name], self.frozen.get(name, {}))


class Blocks(NamedTuple):
    """A ResNet's residual blocks: ``kind`` "bottleneck" or "basic", the stride on the 1x1
    conv (the caffe style) or on the 3x3, and ``norm`` "frozen_bn" or "group"."""

    kind: str
    stride_in_1x1: bool
    norm: str


def conv_norm(g: Graph, x: str, w: Weights, conv_name: str, norm: str, stride: int, relu: bool,
              name: str) -> str:
    """conv ``conv_name`` (no bias) -> its norm (the name with "conv" -> "bn"): FrozenBN (folded
    into the conv: per output channel ``a = scale / sqrt(var + BN_EPS)``,
    ``b = bias - mean * a``, in float64) or GroupNorm -> optional ReLU."""
    from mtgrasp_jax.layers.resnet import BN_EPS

    params, frozen = w
    norm_name = conv_name.replace("conv", "bn")

    kernel = f32(params[conv_name]["kernel"])
    pad = kernel.shape[0] // 2
    if norm == "frozen_bn":
        bn = frozen[norm_name]
        a = (np.asarray(bn["scale"], np.float64)
             / np.sqrt(np.asarray(bn["var"], np.float64) + float(BN_EPS)))
        b = np.asarray(bn["bias"], np.float64) - np.asarray(bn["mean"], np.float64) * a
        y = conv(g, x, kernel.astype(np.float64) * a, b, stride, pad, f"{name}/{conv_name}")
    elif norm == "group":
        y = conv(g, x, kernel, None, stride, pad, f"{name}/{conv_name}")
        gn = params[norm_name]["gn"]
        y = group_norm(g, y, gn["scale"], gn["bias"], f"{name}/{norm_name}")
    else:
        raise ValueError(f"unknown norm {norm!r}")
    return g.op("Relu", [y], f"{name}/{conv_name}_relu") if relu else y


def res_block(g: Graph, x: str, blocks: Blocks, w: Weights, stride: int, name: str) -> str:
    """Bottleneck / BasicBlock of layers/resnet.py on NCHW ``x``."""
    kind = blocks.kind

    def cn(inp, i, s, relu, conv_name=None):
        return conv_norm(g, inp, w, conv_name or f"conv{i}", blocks.norm, s, relu, name)

    if kind == "bottleneck":
        s1, s2 = (stride, 1) if blocks.stride_in_1x1 else (1, stride)
        y = cn(x, 1, s1, True)
        y = cn(y, 2, s2, True)
        y = cn(y, 3, 1, False)
    elif kind == "basic":
        y = cn(x, 1, stride, True)
        y = cn(y, 2, 1, False)
    else:
        raise ValueError(f"unknown block kind {kind!r}")
    sc = x
    if "downsample_conv" in w.params:
        sc = cn(x, 0, stride, False, conv_name="downsample_conv")
    elif stride != 1:
        raise ValueError(f"{name}: a strided block without a projection shortcut")
    return g.op("Relu", [g.op("Add", [y, sc], f"{name}/residual")], f"{name}/out")


def stage(g: Graph, x: str, blocks: Blocks, w: Weights, num_blocks: int, stride: int,
          name: str) -> str:
    """``resnet.ResNetStage``: ``num_blocks`` blocks block_0.., the first with ``stride``."""
    for j in range(num_blocks):
        blk = f"block_{j}"
        if blk not in w.params:
            raise ValueError(f"{name}: missing {blk} in the parameters")
        x = res_block(g, x, blocks, w.child(blk), stride if j == 0 else 1, f"{name}/{blk}")
    if f"block_{num_blocks}" in w.params:
        raise ValueError(f"{name}: more than {num_blocks} blocks in the parameters")
    return x


def max_pool_3x3_s2(g: Graph, x: str, h: int, w: int, mode: str, name: str) -> str:
    """layers/resnet.max_pool_3x3_s2 on NCHW ``x`` of spatial size (h, w): -inf Pad + VALID."""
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


def conv5(g: Graph, x: str, head, params: dict, frozen: dict, name: str) -> str:
    """``resnet.ResNetConv5Head`` (layer4) on NCHW ``x``; ``head`` is the bound Flax module."""
    from mtgrasp_jax.layers.resnet import arch_spec

    kind, sizes, _ = arch_spec(head.depth, base_width=head.base_width)
    n = head.num_blocks if head.num_blocks is not None else sizes[3]
    return stage(g, x, Blocks(kind, head.style == "caffe", head.norm),
                 Weights(params, frozen).child("layer4"), n, head.stride, f"{name}/layer4")


def spatial_mean(g: Graph, x: str, name: str) -> str:
    return g.op("ReduceMean", [x], name, axes=[2, 3], keepdims=0)


def dense(g: Graph, x: str, params: dict, name: str) -> str:
    return g.op("Gemm", [x, g.const(params["kernel"], f"{name}/W"),
                         g.const(params["bias"], f"{name}/B")], name)


def layer_folded(params: dict, frozen: dict, layer: str, bn: str) -> tuple[np.ndarray, np.ndarray]:
    """(kernel, bias) of ``params[layer]``, with the inference-mode BatchNorm ``bn`` that
    follows it folded in when the module has one (``layers.batch_norm``: the grasp trunk's
    ``eval_bn``, the relation MLP's ``batch_norm``; a bias-free layer then gets a bias)."""
    from mtgrasp_jax.layers.batch_norm import fold_batch_norm

    kernel, bias = params[layer]["kernel"], params[layer].get("bias")
    if bn in params:
        return fold_batch_norm(kernel, bias, params[bn], frozen[bn])
    return f32(kernel), None if bias is None else f32(bias)


def dense_relu_stack(g: Graph, x: str, params: dict, count: int, name: str,
                     frozen: dict | None = None) -> str:
    """Gemm + Relu per layer fc0 .. fc{count - 1} (each with its BatchNorm bn{i}, in
    ``params`` / ``frozen``, folded in when it has one)."""
    for i in range(count):
        w, b = layer_folded(params, frozen or {}, f"fc{i}", f"bn{i}")
        x = g.op("Relu", [dense(g, x, dict(kernel=w, bias=b), f"{name}/fc{i}")],
                 f"{name}/relu{i}")
    return x


def roi_mlp(g: Graph, x: str, channels: int, grid: int, head, params: dict, name: str) -> str:
    """``roi_mlp.RoIMLP`` on the NHWC RoIs ``x`` (R, g, g, channels): flatten row-major
    (y, x, c), as the JAX reshape does (so NOT the NCHW layout used elsewhere in the graphs),
    then Gemm + Relu per width of ``head.dims`` (the bound Flax module) -> (R, dims[-1])."""
    size = grid * grid * channels
    fan_in = int(np.shape(params["fc0"]["kernel"])[0])
    if fan_in != size:
        raise ValueError(f"{name}: fc0 takes {fan_in} inputs, the pooled RoIs flatten to "
                         f"{grid}*{grid}*{channels} = {size}")
    y = g.op("Reshape", [x, g.ints([-1, size], f"{name}/flat_shape")], f"{name}/flat")
    return dense_relu_stack(g, y, params, len(head.dims), name)
