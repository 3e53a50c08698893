"""ResNet C4 backbone and conv5 RoI head (Flax Linen, NHWC) with frozen BatchNorm.

Layout of the variables (what ``init`` returns and what :mod:`mtgrasp_jax.weights` fills):

``ResNetC4`` (applied on its own; inside a bigger model everything sits under that module's name)::

    params/stem/conv1/kernel                       (7, 7, 3, stem_width)      HWIO
    frozen/stem/bn1/{scale,bias,mean,var}          (stem_width,)
    params/layer{1,2,3}/block_{j}/conv{1,2,3}/kernel
    frozen/layer{1,2,3}/block_{j}/bn{1,2,3}/{scale,bias,mean,var}
    params/layer{k}/block_0/downsample_conv/kernel  (only where the shape changes)
    frozen/layer{k}/block_0/downsample_bn/{scale,bias,mean,var}

``ResNetConv5Head``: the same below ``layer4``. BasicBlocks have conv1/conv2 (bn1/bn2) only.

Convolution kernels are the only trainable variables ("params"); every BatchNorm is frozen and
lives in the separate collection "frozen", so an optimiser over "params" never sees it.

Input of the backbone: the already-normalised image, (N, H, W, 3) float; use
:func:`mtgrasp_jax.layers.image.normalise_image` with the style of the weights. Output:
(N, H4, W4, C4) where the spatial size follows PyTorch's arithmetic (conv 7x7/2 pad 3, pool
3x3/2 pad 1, two 3x3/2 or 1x1/2 convs), see :func:`feature_size`: for H divisible by 16 it is
exactly H/16.

Styles:

* ``'torchvision'``: stride of a bottleneck on its 3x3 conv.
* ``'caffe'``: stride on the first 1x1 conv (MSRA / Faster R-CNN caffe weights).

Each style's input normalisation is in :mod:`mtgrasp_jax.layers.image`.

Blocks are unrolled Python loops (``nn.scan`` over conv blocks is 5-18x slower on XLA:CPU when
differentiated).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mtgrasp_jax.layers.image import check_style

Dtype = Any

STAGES = ("stem", "layer1", "layer2", "layer3")
BN_EPS = 1e-5

# depth -> (block kind, blocks per stage layer1..layer4, base width)
_ARCH: dict[int | str, tuple[str, tuple[int, int, int, int], int]] = {
    101: ("bottleneck", (3, 4, 23, 3), 64),
    50: ("bottleneck", (3, 4, 6, 3), 64),
    18: ("basic", (2, 2, 2, 2), 64),
    "tiny": ("basic", (1, 1, 1, 1), 16),
}
_EXPANSION = {"bottleneck": 4, "basic": 1}

# He-normal (fan_out), the usual ResNet initialisation; only matters without pretrained weights.
_kernel_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def canonical_depth(depth: int | str) -> int | str:
    """101, '101', 50, 18 or 'tiny' -> 101 | 50 | 18 | 'tiny'; ValueError otherwise."""
    if isinstance(depth, str) and depth.strip().isdigit():
        depth = int(depth)
    if isinstance(depth, str):
        depth = depth.strip().lower()
    if depth not in _ARCH:
        raise ValueError(f"unknown ResNet depth {depth!r}; expected one of 101, 50, 18, 'tiny'")
    return depth


def arch_spec(
    depth: int | str, stage_sizes: Sequence[int] | None = None, base_width: int | None = None
) -> tuple[str, tuple[int, int, int, int], int]:
    """(block kind 'bottleneck'|'basic', blocks in layer1..layer4, base width).

    ``stage_sizes`` may give 3 (layer1..3, layer4 keeps the default) or 4 numbers.
    """
    kind, sizes, width = _ARCH[canonical_depth(depth)]
    if stage_sizes is not None:
        s = tuple(int(v) for v in stage_sizes)
        if len(s) == 3:
            s = s + (sizes[3],)
        if len(s) != 4 or min(s) < 1:
            raise ValueError(f"stage_sizes must be 3 or 4 positive ints, got {stage_sizes!r}")
        sizes = s
    if base_width is not None:
        width = int(base_width)
    return kind, sizes, width


def out_channels(depth: int | str, base_width: int | None = None) -> tuple[int, int]:
    """(C4, C5): channels of the backbone output and of the conv5 head output.

    101/50 -> (1024, 2048); 18 -> (256, 512); 'tiny' -> (64, 128).
    """
    kind, _, width = arch_spec(depth, base_width=base_width)
    e = _EXPANSION[kind]
    return width * 4 * e, width * 8 * e


class FrozenBatchNorm(nn.Module):
    """Inference-mode BatchNorm with fixed statistics: (x - mean) / sqrt(var + eps) * scale + bias.

    Variables (collection "frozen", float32, shape (C,)): scale (init 1), bias (0), mean (0),
    var (1). Computed as x * a + b with a, b folded in float32 and cast to ``dtype``.
    Input (..., C) -> output (..., C) in ``dtype``.
    """

    epsilon: float = BN_EPS
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        scale = self.variable("frozen", "scale", lambda: jnp.ones((c,), jnp.float32))
        bias = self.variable("frozen", "bias", lambda: jnp.zeros((c,), jnp.float32))
        mean = self.variable("frozen", "mean", lambda: jnp.zeros((c,), jnp.float32))
        var = self.variable("frozen", "var", lambda: jnp.ones((c,), jnp.float32))
        a = scale.value.astype(jnp.float32) * jax.lax.rsqrt(
            var.value.astype(jnp.float32) + self.epsilon
        )
        b = bias.value.astype(jnp.float32) - mean.value.astype(jnp.float32) * a
        return x.astype(self.dtype) * a.astype(self.dtype) + b.astype(self.dtype)


NORMS = ("frozen_bn", "group")


def _norm(kind: str, dtype: Dtype, name: str) -> nn.Module:
    """The normalisation after each conv: ``'frozen_bn'`` (the paper's, for pretrained weights:
    :class:`FrozenBatchNorm`, collection "frozen") or ``'group'`` (trainable GroupNorm with up to
    32 groups, collection "params": for backbones trained from scratch, where an identity
    FrozenBN would leave the network unnormalised)."""
    if kind == "frozen_bn":
        return FrozenBatchNorm(dtype=dtype, name=name)
    if kind == "group":
        return _GroupNorm(dtype=dtype, name=name)
    raise ValueError(f"unknown norm {kind!r}; expected one of {NORMS}")


def groupnorm_groups(channels: int) -> int:
    """Groups of the ``'group'`` norm for ``channels``: the largest of 32, 16, ..., 2 that divides
    it with at least 2 channels per group (else 1)."""
    return next(g for g in (32, 16, 8, 4, 2, 1)
                if (channels % g == 0 and channels // g >= 2) or g == 1)


class _GroupNorm(nn.Module):
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        return nn.GroupNorm(num_groups=groupnorm_groups(x.shape[-1]), dtype=self.dtype,
                            param_dtype=jnp.float32, name="gn")(x)


def _conv(features: int, k: int, stride: int, dtype: Dtype, name: str) -> nn.Conv:
    """PyTorch-equivalent conv: explicit padding k//2 (7x7 -> 3, 3x3 -> 1, 1x1 -> 0), no bias."""
    p = k // 2
    return nn.Conv(
        features,
        kernel_size=(k, k),
        strides=(stride, stride),
        padding=((p, p), (p, p)),
        use_bias=False,
        dtype=dtype,
        param_dtype=jnp.float32,
        kernel_init=_kernel_init,
        name=name,
    )


class Bottleneck(nn.Module):
    """1x1 (width) -> 3x3 (width) -> 1x1 (4 * width), each + FrozenBN, residual, ReLU.

    (N, H, W, Cin) -> (N, H', W', 4 * width), H' = floor((H - 1) / stride) + 1.
    ``stride_in_1x1``: caffe style (stride on conv1) vs torchvision (stride on conv2).
    Projection shortcut (downsample_conv 1x1/stride + downsample_bn) when the shape changes.
    """

    width: int
    stride: int = 1
    stride_in_1x1: bool = False
    dtype: Dtype = jnp.float32
    norm: str = "frozen_bn"

    @nn.compact
    def __call__(self, x):
        out_ch = self.width * 4
        s1, s2 = (self.stride, 1) if self.stride_in_1x1 else (1, self.stride)
        y = _conv(self.width, 1, s1, self.dtype, "conv1")(x)
        y = nn.relu(_norm(self.norm, self.dtype, "bn1")(y))
        y = _conv(self.width, 3, s2, self.dtype, "conv2")(y)
        y = nn.relu(_norm(self.norm, self.dtype, "bn2")(y))
        y = _conv(out_ch, 1, 1, self.dtype, "conv3")(y)
        y = _norm(self.norm, self.dtype, "bn3")(y)
        if self.stride != 1 or x.shape[-1] != out_ch:
            sc = _conv(out_ch, 1, self.stride, self.dtype, "downsample_conv")(x)
            sc = _norm(self.norm, self.dtype, "downsample_bn")(sc)
        else:
            sc = x.astype(self.dtype)
        return nn.relu(y + sc)


class BasicBlock(nn.Module):
    """3x3 (width, stride) -> 3x3 (width), each + FrozenBN, residual, ReLU.

    (N, H, W, Cin) -> (N, H', W', width). ``stride_in_1x1`` is accepted and ignored (no 1x1).
    """

    width: int
    stride: int = 1
    stride_in_1x1: bool = False
    dtype: Dtype = jnp.float32
    norm: str = "frozen_bn"

    @nn.compact
    def __call__(self, x):
        y = _conv(self.width, 3, self.stride, self.dtype, "conv1")(x)
        y = nn.relu(_norm(self.norm, self.dtype, "bn1")(y))
        y = _conv(self.width, 3, 1, self.dtype, "conv2")(y)
        y = _norm(self.norm, self.dtype, "bn2")(y)
        if self.stride != 1 or x.shape[-1] != self.width:
            sc = _conv(self.width, 1, self.stride, self.dtype, "downsample_conv")(x)
            sc = _norm(self.norm, self.dtype, "downsample_bn")(sc)
        else:
            sc = x.astype(self.dtype)
        return nn.relu(y + sc)


_BLOCKS = {"bottleneck": Bottleneck, "basic": BasicBlock}


class ResNetStage(nn.Module):
    """``num_blocks`` blocks named block_0.. (unrolled); the first carries the stride."""

    kind: str
    num_blocks: int
    width: int
    stride: int = 1
    stride_in_1x1: bool = False
    dtype: Dtype = jnp.float32
    norm: str = "frozen_bn"

    @nn.compact
    def __call__(self, x):
        block = _BLOCKS[self.kind]
        for j in range(self.num_blocks):
            x = block(
                width=self.width,
                stride=self.stride if j == 0 else 1,
                stride_in_1x1=self.stride_in_1x1,
                dtype=self.dtype,
                norm=self.norm,
                name=f"block_{j}",
            )(x)
        return x


def max_pool_3x3_s2(x, mode: str = "pytorch"):
    """3x3 / stride-2 max pool over (N, H, W, C).

    ``'pytorch'``: padding 1, floor mode (torchvision): H' = floor((H - 1) / 2) + 1.
    ``'caffe'``: padding 0, ceil mode (the caffe ResNet / jwyang faster-rcnn.pytorch stem):
    H' = ceil((H - 3) / 2) + 1. Both are written as -inf padding + VALID pooling (this is what
    exports to ONNX correctly).
    """
    h, w = x.shape[1], x.shape[2]
    if mode == "pytorch":
        pads = ((1, 1), (1, 1))
    elif mode == "caffe":
        # ceil mode: pad at the end so that the last (partial) window exists.
        pads = tuple((0, (-(n - 3)) % 2) if n >= 3 else (0, 3 - n) for n in (h, w))
    else:
        raise ValueError(f"unknown pool mode {mode!r}; expected 'pytorch' or 'caffe'")
    neg = jnp.array(-jnp.inf, dtype=x.dtype)
    x = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)), constant_values=neg)
    return nn.max_pool(x, window_shape=(3, 3), strides=(2, 2), padding="VALID")


class Stem(nn.Module):
    """conv1 7x7/2 (pad 3) -> bn1 -> ReLU -> max pool 3x3/2.

    (N, H, W, 3) -> (N, H/4, W/4, width).
    """

    width: int = 64
    pool: str = "pytorch"
    dtype: Dtype = jnp.float32
    norm: str = "frozen_bn"

    @nn.compact
    def __call__(self, x):
        x = _conv(self.width, 7, 2, self.dtype, "conv1")(x)
        x = nn.relu(_norm(self.norm, self.dtype, "bn1")(x))
        return max_pool_3x3_s2(x, self.pool)


def _check_frozen(frozen_stages: Sequence[str]) -> tuple[str, ...]:
    fs = tuple(frozen_stages)
    if fs != STAGES[: len(fs)]:
        raise ValueError(
            f"frozen_stages must be a prefix of {STAGES} (a stop_gradient on a stage's output "
            f"also stops its inputs), got {fs!r}"
        )
    return fs


class ResNetC4(nn.Module):
    """ResNet up to conv4 (stem, layer1 stride 1, layer2 stride 2, layer3 stride 2): stride 16.

    Input (N, H, W, 3), already normalised (``layers/image.normalise_image``); output
    (N, H/16, W/16, C4) in ``dtype`` with C4 = ``out_channels(depth)[0]`` (1024 for 50/101,
    256 for 18, 64 for 'tiny').

    Attributes:
      depth: 101 | 50 | 18 | 'tiny' (BasicBlocks for 18 and tiny; tiny: one block per stage,
        widths 16/32/64, stem 16).
      style: 'caffe' (stride on the first 1x1) | 'torchvision' (stride on the 3x3).
      frozen_stages: a prefix of ('stem', 'layer1', 'layer2', 'layer3'); the output of each is
        wrapped in ``jax.lax.stop_gradient`` (no gradient reaches them: saves backward work).
        The trainer should also mask those params out of the optimiser (weight decay).
      dtype: compute dtype (params stay float32).
      stage_sizes: override blocks per stage (layer1..layer3 [, layer4]).
      base_width: override the width of layer1 (doubles per stage; also the stem width).
      stem_pool: 'pytorch' (pad 1, default) or 'caffe' (pad 0, ceil mode), see
        :func:`max_pool_3x3_s2`.
    """

    depth: int | str = 101
    style: str = "caffe"
    frozen_stages: Sequence[str] = ("stem", "layer1")
    dtype: Dtype = jnp.float32
    stage_sizes: Sequence[int] | None = None
    base_width: int | None = None
    stem_pool: str = "pytorch"
    norm: str = "frozen_bn"

    @nn.compact
    def __call__(self, x):
        """x (N, H, W, 3) -> C4 (N, H/16, W/16, C4)."""
        kind, sizes, width = arch_spec(self.depth, self.stage_sizes, self.base_width)
        s1x1 = check_style(self.style) == "caffe"
        frozen = _check_frozen(self.frozen_stages)
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"expected (N, H, W, 3) input, got shape {x.shape}")

        x = Stem(width=width, pool=self.stem_pool, dtype=self.dtype, norm=self.norm,
                 name="stem")(x)
        if "stem" in frozen:
            x = jax.lax.stop_gradient(x)
        for i, stride in enumerate(LAYER_STRIDES):
            name = f"layer{i + 1}"
            x = ResNetStage(
                kind=kind,
                num_blocks=sizes[i],
                width=width * 2**i,
                stride=stride,
                stride_in_1x1=s1x1,
                dtype=self.dtype,
                norm=self.norm,
                name=name,
            )(x)
            if name in frozen:
                x = jax.lax.stop_gradient(x)
        return x


class ResNetConv5Head(nn.Module):
    """ResNet layer4 as the Faster R-CNN C4 RoI head (first block stride ``stride``, default 1).

    Input (R, 7, 7, C4) -> output (R, 7, 7, C5) in ``dtype``; C5 = 2048 for 50/101 (3
    bottlenecks), 512 for 18 (2 basic blocks), 128 for 'tiny' (1 basic block). Submodule name
    'layer4'; ``frozen=True`` wraps the output in stop_gradient; ``spatial_mean=True`` returns
    the float32 mean over the 7 x 7 cells instead, (R, C5): the RoI's feature vector.
    """

    depth: int | str = 101
    style: str = "caffe"
    dtype: Dtype = jnp.float32
    num_blocks: int | None = None
    base_width: int | None = None
    stride: int = 1
    frozen: bool = False
    norm: str = "frozen_bn"
    spatial_mean: bool = False

    @nn.compact
    def __call__(self, x):
        kind, sizes, width = arch_spec(self.depth, base_width=self.base_width)
        s1x1 = check_style(self.style) == "caffe"
        c4, _ = out_channels(self.depth, self.base_width)
        if x.shape[-1] != c4:
            raise ValueError(
                f"conv5 head of depth {self.depth!r} expects {c4} input channels, "
                f"got shape {x.shape}"
            )
        x = ResNetStage(
            kind=kind,
            num_blocks=self.num_blocks if self.num_blocks is not None else sizes[3],
            width=width * 8,
            stride=self.stride,
            stride_in_1x1=s1x1,
            dtype=self.dtype,
            norm=self.norm,
            name="layer4",
        )(x)
        if self.frozen:
            x = jax.lax.stop_gradient(x)
        if self.spatial_mean:
            return jnp.mean(x.astype(jnp.float32), axis=(1, 2))
        return x


class Conv5Spec(NamedTuple):
    """The conv5 RoI head's settings (:class:`ResNetConv5Head`), from a ``model.backbone``
    config: the backbone's depth, style and norm, ``conv5_stride``; with custom
    ``stage_sizes`` also ``base_width`` and ``conv5_blocks``."""

    depth: int | str
    style: str
    dtype: Dtype
    norm: str
    stride: int
    num_blocks: int | None = None
    base_width: int | None = None

    @classmethod
    def from_config(cls, backbone_cfg, dtype) -> Conv5Spec:
        bb = backbone_cfg
        custom = bool(bb.stage_sizes)
        return cls(bb.depth, bb.style, dtype, bb.norm, bb.conv5_stride,
                   bb.conv5_blocks if custom else None, bb.base_width if custom else None)

    def build(self, name: str) -> ResNetConv5Head:
        """A conv5 copy named ``name`` returning RoI feature vectors (``spatial_mean``)."""
        return ResNetConv5Head(**self._asdict(), spatial_mean=True, name=name)


def backbone_from_config(backbone_cfg, dtype) -> ResNetC4:
    """The :class:`ResNetC4` of a ``model.backbone`` config (``base_width`` counts only with
    custom ``stage_sizes``)."""
    bb = backbone_cfg
    kw = dict(stage_sizes=tuple(bb.stage_sizes), base_width=bb.base_width) if bb.stage_sizes \
        else {}
    return ResNetC4(depth=bb.depth, style=bb.style, dtype=dtype, norm=bb.norm,
                    frozen_stages=tuple(bb.frozen_stages), stem_pool=bb.stem_pool, **kw)


FEATURE_STRIDE = 16              # input pixels per C4 cell
LAYER_STRIDES = (1, 2, 2)        # layer1..layer3


def stem_size(n: int, stem_pool: str = "pytorch") -> int:
    """Spatial size of the stem's output (stride 4) for an input side of n pixels."""
    n = (n + 2 * 3 - 7) // 2 + 1  # conv1 7x7/2 pad 3
    return int((n - 1) // 2 + 1 if stem_pool == "pytorch" else -(-(n - 3) // 2) + 1)


def feature_size(n: int, stem_pool: str = "pytorch") -> int:
    """Spatial size of the C4 map for an input side of n pixels (PyTorch conv arithmetic)."""
    n = stem_size(n, stem_pool)
    for stride in LAYER_STRIDES[1:]:  # 3x3 pad 1 and 1x1 pad 0 agree
        n = (n - 1) // stride + 1
    return int(n)


__all__ = [
    "BN_EPS",
    "FEATURE_STRIDE",
    "LAYER_STRIDES",
    "STAGES",
    "BasicBlock",
    "Bottleneck",
    "Conv5Spec",
    "FrozenBatchNorm",
    "ResNetC4",
    "ResNetConv5Head",
    "ResNetStage",
    "Stem",
    "arch_spec",
    "backbone_from_config",
    "canonical_depth",
    "feature_size",
    "max_pool_3x3_s2",
    "out_channels",
    "stem_size",
]
