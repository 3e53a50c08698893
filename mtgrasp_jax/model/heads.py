"""The network's heads (Flax Linen): RPN, object, grasp and relationship (OP2L) heads.

Shapes use B images, R RoIs, A anchors per feature-map cell, k oriented anchors per RoI cell,
C object classes including background, P ordered pairs.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp

from mtgrasp_jax.labels import NUM_RELATIONS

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


class ObjectHead(nn.Module):
    """Pooled conv5 features (R, 7, 7, C5) -> spatial mean -> class logits (R, C) and
    class-specific deltas (R, C, 4)."""

    num_classes: int

    @nn.compact
    def __call__(self, conv5):
        x = jnp.mean(conv5.astype(jnp.float32), axis=(1, 2))
        logits = nn.Dense(self.num_classes, kernel_init=_normal(0.01), name="cls")(x)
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
    """OP2L classifier: concatenated (o1, o2, union) features (P, 3*C5) -> MLP -> (P, 3) logits."""

    hidden: Sequence[int] = (2048, 2048)

    @nn.compact
    def __call__(self, f1, f2, fu):
        x = jnp.concatenate([f1, f2, fu], axis=-1).astype(jnp.float32)
        for i, h in enumerate(self.hidden):
            x = nn.relu(nn.Dense(h, kernel_init=_normal(0.01), name=f"fc{i}")(x))
        return nn.Dense(NUM_RELATIONS, kernel_init=_normal(0.01), name="cls")(x)
