"""The network's heads (Flax Linen): RPN, object, grasp and relationship (OP2L) heads.

Shapes use B images, R RoIs, A anchors per feature-map cell, k oriented anchors per RoI cell,
C object classes including background, P ordered pairs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mtgrasp_jax.labels import NUM_RELATIONS
from mtgrasp_jax.model.resnet import groupnorm_groups

_normal = nn.initializers.normal


class RPNHead(nn.Module):
    """3x3 conv + ReLU, then 1x1 objectness and 1x1 box deltas.

    features (B, h, w, C4) -> logits (B, h*w*A) (objectness, sigmoid), deltas (B, h*w*A, 4),
    ordered (y, x, a) like ``ops.anchors.rpn_anchors``.
    """

    num_anchors: int
    hidden: int = 512
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, features):
        x = nn.relu(nn.Conv(self.hidden, (3, 3), padding=1, dtype=self.dtype,
                            kernel_init=_normal(0.01), name="conv")(features))
        logits = nn.Conv(self.num_anchors, (1, 1), dtype=self.dtype,
                         kernel_init=_normal(0.01), name="cls")(x)
        deltas = nn.Conv(self.num_anchors * 4, (1, 1), dtype=self.dtype,
                         kernel_init=_normal(0.01), name="box")(x)
        b = features.shape[0]
        return (logits.reshape(b, -1).astype(jnp.float32),
                deltas.reshape(b, -1, 4).astype(jnp.float32))


class RoIMLP(nn.Module):
    """The light RoI feature extractor: pooled features (R, g, g, C) -> flatten (row-major
    y, x, c) -> Dense + ReLU for each width in ``dims`` -> (R, dims[-1]).

    The alternative to the conv5 head (``model.roi.head = "mlp"``, Detectron's "2fc" box head):
    it keeps the RoI's spatial layout, which the spatial mean after conv5 averages away.
    """

    dims: Sequence[int] = (512, 512)

    @nn.compact
    def __call__(self, pooled):
        x = pooled.astype(jnp.float32).reshape(pooled.shape[0], -1)
        for i, h in enumerate(self.dims):
            x = nn.relu(nn.Dense(h, kernel_init=nn.initializers.he_normal(), name=f"fc{i}")(x))
        return x


class RoIPixelBranch(nn.Module):
    """The object head's view of an RoI's pixels: its silhouette at a few pixels per cell.

    Input (R, s, s, 3): the normalised RGB image RoIAligned over the RoI at s x s
    (``model.roi.pixel_size``; no gradient to the image). A 3x3 conv of ``widths[0]`` at
    stride 1, then one 3x3 conv at stride 2 for each further width, each with ReLU ->
    (R, s / 2^(len(widths) - 1), ...) = (R, g, g, widths[-1]), the RoIAlign grid of the C4
    features, to which ``MultiTaskNet.object_outputs`` concatenates it on the channel axis.

    Not in the paper. Meant for thin bars and L-shapes, one or two cells of stride-16 features
    wide, whose boxes and the boxes of their parts look alike at 7 x 7. On the synthetic
    scenes at s = 14 it did not find more of them (README "Architecture"), so no config
    turns it on.
    """

    widths: Sequence[int] = (16, 32, 32)

    @nn.compact
    def __call__(self, x):
        he = nn.initializers.he_normal()
        f = x.astype(jnp.float32)
        for i, w in enumerate(self.widths):
            st = 1 if i == 0 else 2
            f = nn.relu(nn.Conv(w, (3, 3), strides=st, padding=1, kernel_init=he,
                                name=f"conv{i}")(f))
        return f


class PairPixelBranch(nn.Module):
    """Which of two boxes' contents fills their overlap: a region comparison on pixels.

    Input (P, s, s, Cp + 2): the normalised RGB image (Cp = 3) or the backbone stem's
    features (Cp = the stem's width; ``relation.pixel_source = "stem"``) RoIAligned over the
    union box of (o1, o2) at s x s, then the two boxes' masks
    (``geometry.boxes.box_coverage_grid``: o1, then o2) as the last two channels.
    A fully convolutional embedding (3x3 convs of ``widths`` at stride 1 with ReLU, none if
    ``widths`` is empty, then a 1x1 conv to ``embed`` channels) is averaged over three
    regions: the overlap (m1 * m2), o1 only (m1 * (1 - m2)) and o2 only (m2 * (1 - m1)). The
    means fi, f1, f2, their differences fi - f1, fi - f2 and squared differences go through
    Dense + ReLU per ``dims`` -> (P, dims[-1]). With ``gated``
    (``model.relation.gated_regions``) a zero-initialised 1x1 conv ``gate`` on the last 3x3
    conv's output gives each cell a weight per region and
    the overlap's cells are compared with o1's and o2's means one by one
    (``region_comparison``).

    Not in the paper (``model.relation.pixel_size > 0`` turns it on). The object on top is the
    one whose appearance fills the overlap; comparing region means is an inductive bias that
    generalises from a few thousand pairs, where a CNN with a flattening head (or the spatial
    mean of stride-16 features) memorises them (measured on the synthetic scenes: 73% vs
    59% held-out direction accuracy from 6420 training pairs). A box region is mostly table
    and other objects; the gates let the means leave those out (this branch alone, trained on
    the 30482 true-box pairs of the synthetic training split: 73.2% of the test split's
    on-top directions plain, 77.9% with these gates and the cell comparison; see README
    "Architecture").
    """

    widths: Sequence[int] = (16, 32)
    embed: int = 32
    dims: Sequence[int] = (64,)
    gated: bool = False

    @nn.compact
    def __call__(self, x):
        x = x.astype(jnp.float32)
        m1, m2 = x[..., -2:-1], x[..., -1:]
        he = nn.initializers.he_normal()
        f = x
        for i, w in enumerate(self.widths):
            f = nn.relu(nn.Conv(w, (3, 3), padding=1, kernel_init=he, name=f"conv{i}")(f))
        gates = (nn.Conv(3, (1, 1), kernel_init=nn.initializers.zeros, name="gate")(f)
                 if self.gated else None)
        f = nn.Conv(self.embed, (1, 1), kernel_init=he, name="embed")(f)
        z = region_comparison(f, m1, m2, gates)
        for i, h in enumerate(self.dims):
            z = nn.relu(nn.Dense(h, kernel_init=he, name=f"fc{i}")(z))
        return z


def region_comparison(f, m1, m2, gates=None):
    """The region statistics of ``PairPixelBranch`` and ``RegionStatsBranch``.

    f (P, s, s, E) an embedding of the union box; m1, m2 (P, s, s, 1) the coverage of o1 and
    o2. The means of f over the overlap (m1 * m2), o1 only (m1 * (1 - m2)) and o2 only
    (m2 * (1 - m1)): fi, f1, f2 -> (P, 7E) = [fi - f1, fi - f2, (fi - f1)^2, (fi - f2)^2,
    fi, f1, f2]. An empty region has mean 0.

    gates (P, s, s, 3) or None: logits of per-cell weights for the overlap, o1-only and o2-only
    regions. Each region's mean is then taken with the weights region * sigmoid(gate), and
    four features compare the overlap's cells with o1's and o2's means: with per-cell
    d1 = |f - f1|^2, d2 = |f - f2|^2 and p1 = sigmoid(d2 - d1) (the cell looks like o1), the
    gated overlap means of p1, d1 and d2 and the plain overlap mean of p1 -> (P, 7E + 4) =
    [the 7E above, p1 (gated), p1 (plain), d1 (gated), d2 (gated)].
    """
    def region_mean(v, w):
        return jnp.sum(v * w, axis=(1, 2)) / (jnp.sum(w, axis=(1, 2)) + 1e-3)

    regions = [m1 * m2, m1 * (1.0 - m2), m2 * (1.0 - m1)]
    weights = regions if gates is None else [
        r * nn.sigmoid(gates[..., k:k + 1]) for k, r in enumerate(regions)]
    fi, f1, f2 = (region_mean(f, w) for w in weights)
    out = [fi - f1, fi - f2, (fi - f1) ** 2, (fi - f2) ** 2, fi, f1, f2]
    if gates is not None:
        d1 = jnp.sum((f - f1[:, None, None]) ** 2, axis=-1, keepdims=True)
        d2 = jnp.sum((f - f2[:, None, None]) ** 2, axis=-1, keepdims=True)
        p1 = nn.sigmoid(d2 - d1)
        out += [region_mean(p1, weights[0]), region_mean(p1, regions[0]),
                region_mean(jnp.concatenate([d1, d2], -1), weights[0])]
    return jnp.concatenate(out, -1)


class RegionStatsBranch(nn.Module):
    """The same region comparison on the union RoI's pooled C4 features (not pixels).

    Input: pooled (P, g, g, C4) and the box masks (P, g, g, 2) (o1, o2) -> a 1x1 conv to
    ``embed`` channels, ``region_comparison``, Dense + ReLU per ``dims`` -> (P, dims[-1]).
    With ``gated`` a zero-initialised 1x1 conv ``gate`` on the pooled features gives the
    region weights (``region_comparison``).
    Not in the paper (``model.relation.region_stats``); it reuses the union RoI the relation
    head pools anyway, so it costs a few small matmuls per pair.
    """

    embed: int = 32
    dims: Sequence[int] = (64,)
    gated: bool = False

    @nn.compact
    def __call__(self, pooled, masks):
        he = nn.initializers.he_normal()
        pooled = pooled.astype(jnp.float32)
        gates = (nn.Conv(3, (1, 1), kernel_init=nn.initializers.zeros, name="gate")(pooled)
                 if self.gated else None)
        f = nn.Conv(self.embed, (1, 1), kernel_init=he, name="embed")(pooled)
        z = region_comparison(f, masks[..., 0:1], masks[..., 1:2], gates)
        for i, h in enumerate(self.dims):
            z = nn.relu(nn.Dense(h, kernel_init=he, name=f"fc{i}")(z))
        return z


class SemanticHead(nn.Module):
    """The class of the object seen at each stride-8 cell (``model.semantic``).

    c3 (B, H/8, W/8, C3) (the backbone's layer2) and c4 (B, H/s, W/s, C4), s = 8 or 16 ->
    logits (B, H/8, W/8, num_classes) float32, class 0 the background. C4 is brought to the
    stride-8 grid by repeating each cell (s / 8)^2 times and concatenated to C3; then a 3x3
    conv, GroupNorm and ReLU per ``widths`` and a 1x1 conv to the logits (a light semantic
    FPN branch). Not in the paper: a dense auxiliary task that gives the backbone a label at
    every cell instead of at a few RoIs, trained on the scenes' object masks
    (``targets.semantic_targets``).
    """

    num_classes: int
    widths: Sequence[int] = (32, 32)

    @nn.compact
    def __call__(self, c3, c4):
        c3 = c3.astype(jnp.float32)
        c4 = c4.astype(jnp.float32)
        f = c3.shape[1] // c4.shape[1]
        if f * c4.shape[1] != c3.shape[1] or f * c4.shape[2] != c3.shape[2]:
            raise ValueError(f"SemanticHead: C3 {c3.shape} is not a whole multiple of C4 "
                             f"{c4.shape}")
        if f > 1:
            c4 = jnp.repeat(jnp.repeat(c4, f, axis=1), f, axis=2)
        x = jnp.concatenate([c3, c4], axis=-1)
        he = nn.initializers.he_normal()
        for i, w in enumerate(self.widths):
            x = nn.Conv(w, (3, 3), padding=1, kernel_init=he, name=f"conv{i}")(x)
            x = nn.relu(nn.GroupNorm(num_groups=groupnorm_groups(w), name=f"gn{i}")(x))
        return nn.Conv(self.num_classes, (1, 1), kernel_init=_normal(0.01), name="logits")(x)


class ObjectMaskHead(nn.Module):
    """Each object's full (amodal) and visible mask, from its pooled C4 features.

    (R, g, g, C4) -> logits (R, 2g, 2g, 2): channel 0 the full mask (the object's whole extent,
    parts under other objects included), channel 1 the visible part, on the 2g x 2g grid of
    the RoI box (cell (p, q) centred at ``x1 + (q + 0.5) w / 2g``, ``y1 + (p + 0.5) h / 2g``).
    3x3 convs of ``widths`` with ReLU, a 2x bilinear upsampling (then the RoI's pixels, if
    given, as more channels), one more 3x3 conv of ``widths[-1]`` and a 1x1 conv to the two
    logits (a light Mask R-CNN mask head, amodal as
    well). Not in the paper (``model.mask``); it trains on the scenes' masks
    (``targets.object_mask_targets``) and feeds the relation head :func:`mask_pair_features`.
    """

    widths: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, x, pixels=None):
        """x (R, g, g, C4); ``pixels`` None or (R, 2g, 2g, Cp), the RoI's pixels on the output
        grid (``model.mask.pixels``), concatenated after the upsampling."""
        x = x.astype(jnp.float32)
        he = nn.initializers.he_normal()
        for i, w in enumerate(self.widths):
            x = nn.relu(nn.Conv(w, (3, 3), padding=1, kernel_init=he, name=f"conv{i}")(x))
        r, g = x.shape[0], x.shape[1]
        x = jax.image.resize(x, (r, 2 * g, 2 * g, x.shape[-1]), "bilinear")
        if pixels is not None:
            x = jnp.concatenate([x, pixels.astype(jnp.float32)], axis=-1)
        x = nn.relu(nn.Conv(self.widths[-1], (3, 3), padding=1, kernel_init=he,
                            name="conv_up")(x))
        return nn.Conv(2, (1, 1), kernel_init=_normal(0.01), name="logits")(x)


def mask_pair_features(m1, m2, eps: float = 1.0):
    """Where two objects overlap and which of them is seen there, from their masks.

    m1, m2 (..., s, s, 2): the probabilities (full, visible) of o1 and o2 on one grid (the
    union box's, ``ops.box_grid.resample_box_grid``). With a = full, v = visible, sums over
    the s x s cells, the overlap O = sum a1 a2, the areas Ak = sum ak, the share of the overlap
    where ok is seen Vk = sum (a1 a2 vk) / O and where it is hidden Hk = sum (a1 a2 (ak - vk))
    / O (``eps`` cells added to each denominator keep empty regions finite):
    -> (..., 7) = [O / A1, O / A2, V1, V2, V1 - V2, H1 - H2, O / s^2].

    The object on top is the one seen in the overlap: o1 lies on o2 when v1 is high and v2
    low there.
    """
    a1, v1 = m1[..., 0], m1[..., 1]
    a2, v2 = m2[..., 0], m2[..., 1]
    overlap = a1 * a2
    so = jnp.sum(overlap, axis=(-2, -1))

    def share(x):
        return jnp.sum(overlap * x, axis=(-2, -1)) / (so + eps)

    s1, s2 = share(v1), share(v2)
    h1, h2 = share(a1 - v1), share(a2 - v2)
    cells = m1.shape[-3] * m1.shape[-2]
    return jnp.stack([so / (jnp.sum(a1, axis=(-2, -1)) + eps),
                      so / (jnp.sum(a2, axis=(-2, -1)) + eps),
                      s1, s2, s1 - s2, h1 - h2, so / cells], axis=-1)


class ObjectHead(nn.Module):
    """RoI feature vectors (R, F) (conv5 + spatial mean, or ``RoIMLP``) -> class logits (R, C)
    and class-specific deltas (R, C, 4).

    ``sigmoid_prior = p`` (``roi.cls_loss = "sigmoid"``): the class logits' biases start at
    log(p / (1 - p)), so each class starts at probability p (RetinaNet's prior), not 0.5."""

    num_classes: int
    sigmoid_prior: float | None = None

    @nn.compact
    def __call__(self, x):
        x = x.astype(jnp.float32)
        bias = nn.initializers.zeros
        if self.sigmoid_prior is not None:
            p = float(self.sigmoid_prior)
            bias = nn.initializers.constant(math.log(p / (1.0 - p)))
        logits = nn.Dense(self.num_classes, kernel_init=_normal(0.01), bias_init=bias,
                          name="cls")(x)
        deltas = nn.Dense(self.num_classes * 4, kernel_init=_normal(0.001), name="box")(x)
        return logits, deltas.reshape(x.shape[0], self.num_classes, 4)


class _Bottleneck(nn.Module):
    """Plain bottleneck ResBlock (1x1 -> 3x3 -> 1x1, identity shortcut), no normalisation.

    The grasp head is trained from scratch; the reference's train-mode BatchNorm here is one of
    the bugs SPEC section 3 says not to copy, so the blocks have conv biases and no BN.
    """

    width: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        y = nn.relu(nn.Conv(self.width, (1, 1), dtype=self.dtype, name="conv1")(x))
        y = nn.relu(nn.Conv(self.width, (3, 3), padding=1, dtype=self.dtype, name="conv2")(y))
        y = nn.Conv(c, (1, 1), dtype=self.dtype, kernel_init=nn.initializers.zeros,
                    name="conv3")(y)
        return nn.relu(x + y)


class GraspHead(nn.Module):
    """Pooled RoI features (R, g, g, C4) -> 3 bottlenecks -> grasp deltas and scores.

    Returns deltas (R, g*g*k, 5) (Eq. 1, normalised by the target std) and logits
    (R, g*g*k, 2) (index 1 = graspable), ordered (iy, ix, a) like ``ops.anchors.grasp_anchors``.
    """

    k: int = 4
    width: int = 256
    num_blocks: int = 3
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, pooled):
        x = pooled.astype(self.dtype)
        for i in range(self.num_blocks):
            x = _Bottleneck(self.width, self.dtype, name=f"block{i}")(x)
        deltas = nn.Conv(5 * self.k, (3, 3), padding=1, dtype=self.dtype,
                         kernel_init=_normal(0.001), name="reg")(x)
        logits = nn.Conv(2 * self.k, (3, 3), padding=1, dtype=self.dtype,
                         kernel_init=_normal(0.01), name="cls")(x)
        r = pooled.shape[0]
        return (deltas.reshape(r, -1, 5).astype(jnp.float32),
                logits.reshape(r, -1, 2).astype(jnp.float32))


class RelationHead(nn.Module):
    """OP2L classifier: concatenated (o1, o2, union) features (P, 3*F) -> MLP -> (P, 3) logits.

    The hidden layers are He-initialised (ReLU): with N(0, 0.01) hidden layers, as for a
    final classifier, the gradient reaching the o1 / o2 / union branches shrinks by about
    0.01 * sqrt(width) per layer, and the branches hardly learn (the head then tells "no
    relation" from the boxes' layout but not which object lies on top). The last layer keeps
    N(0, 0.01).
    """

    hidden: Sequence[int] = (2048, 2048)

    @nn.compact
    def __call__(self, f1, f2, fu):
        x = jnp.concatenate([f1, f2, fu], axis=-1).astype(jnp.float32)
        for i, h in enumerate(self.hidden):
            x = nn.relu(nn.Dense(h, kernel_init=nn.initializers.he_normal(), name=f"fc{i}")(x))
        return nn.Dense(NUM_RELATIONS, kernel_init=_normal(0.01), name="cls")(x)
