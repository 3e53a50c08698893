"""The relation head's pair cues as ONNX ops (``reasoning/pair_cues.py``): the region
comparison, the pixel branch and the region statistics, on NCHW tensors inside.
``docs/onnx.md`` describes the inputs they read."""

from __future__ import annotations

from mtgrasp_jax.onnx.graph import Graph, conv, dense_relu_stack, nhwc_to_nchw


def mask_channels(g: Graph, x: str, first: int, name: str) -> tuple[str, str]:
    """NCHW ``x`` -> its channels ``first`` and ``first + 1``, each (P, 1, s, s) (the
    coverage masks: o1's, then o2's)."""
    c_axis = g.ints([1], f"{name}/channel_axis")
    return tuple(g.op("Slice", [x, g.ints([first + i], f"{name}/m{first + i}_start"),
                                g.ints([first + i + 1], f"{name}/m{first + i}_end"), c_axis],
                      f"{name}/m{first + i}") for i in range(2))


def region_comparison(g: Graph, f: str, m1: str, m2: str, name: str) -> str:
    """``pair_cues.region_comparison`` in NCHW: f (P, E, s, s), m1, m2 (P, 1, s, s) ->
    (P, 7E). Each region mean is ``ReduceSum(v * w, (2, 3)) / (ReduceSum(w, (2, 3)) + 1e-3)``."""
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
    fi, f1, f2 = (region_mean(f, w, tag)
                  for w, tag in zip(regions, ("overlap", "o1", "o2"), strict=True))
    d1 = g.op("Sub", [fi, f1], f"{name}/d1")
    d2 = g.op("Sub", [fi, f2], f"{name}/d2")
    out = [d1, d2, g.op("Mul", [d1, d1], f"{name}/d1_sq"), g.op("Mul", [d2, d2], f"{name}/d2_sq"),
           fi, f1, f2]
    return g.op("Concat", out, f"{name}/concat", axis=1)


def pair_pixels(g: Graph, x: str, channels: int, head, params: dict, name: str) -> str:
    """``pair_cues.PairPixelBranch`` on the NHWC crops + masks ``x`` (P, s, s, 3 + 2),
    ``channels`` = 3 + 2 -> (P, dims[-1]).

    NCHW inside: the masks are the last two channels (o1, o2); the 3x3 convs (stride 1, pad 1,
    ReLU) and the 1x1 ``embed`` see all the channels; then :func:`region_comparison` and
    Gemm + Relu per width of ``head.dims`` (the bound Flax module)."""
    x = nhwc_to_nchw(g, x, f"{name}/nchw")
    m1, m2 = mask_channels(g, x, channels - 2, name)
    f = x
    for i in range(len(head.widths)):
        p = params[f"conv{i}"]
        f = g.op("Relu", [conv(g, f, p["kernel"], p["bias"], 1, 1, f"{name}/conv{i}")],
                 f"{name}/relu_conv{i}")
    f = conv(g, f, params["embed"]["kernel"], params["embed"]["bias"], 1, 0, f"{name}/embed")
    z = region_comparison(g, f, m1, m2, name)
    return dense_relu_stack(g, z, params, len(head.dims), name)


def region_stats(g: Graph, pooled: str, masks: str, head, params: dict, name: str) -> str:
    """``pair_cues.RegionStatsBranch`` on the NHWC union RoIs ``pooled`` (P, g, g, C4) and
    ``masks`` (P, g, g, 2) -> (P, dims[-1]): the 1x1 ``embed`` conv, :func:`region_comparison`,
    Gemm + Relu per width of ``head.dims``."""
    x = nhwc_to_nchw(g, pooled, f"{name}/nchw")
    f = conv(g, x, params["embed"]["kernel"], params["embed"]["bias"], 1, 0, f"{name}/embed")
    m = nhwc_to_nchw(g, masks, f"{name}/masks_nchw")
    m1, m2 = mask_channels(g, m, 0, name)
    z = region_comparison(g, f, m1, m2, name)
    return dense_relu_stack(g, z, params, len(head.dims), name)
