"""The light RoI feature extractor of the synthetic default (``roi.head`` / ``relation.head``
= "mlp"; the paper's is the conv5 copy of ``layers/resnet.ResNetConv5Head`` + spatial mean)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax.numpy as jnp

from mtgrasp_jax.layers.resnet import Conv5Spec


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


class RoIBranch(NamedTuple):
    """How a RoI feature branch is built (``roi.head`` / ``relation.head``): ``kind`` "conv5"
    (a copy of the backbone's conv5, ``conv5``, + spatial mean: the paper) or "mlp"
    (:class:`RoIMLP` of widths ``mlp_dims``). Every branch maps pooled RoIs (R, g, g, C) to
    feature vectors (R, F)."""

    kind: str
    conv5: Conv5Spec
    mlp_dims: tuple[int, ...]

    @classmethod
    def from_config(cls, kind: str, mlp_dims, backbone_cfg, dtype) -> RoIBranch:
        return cls(str(kind), Conv5Spec.from_config(backbone_cfg, dtype), tuple(mlp_dims))

    def build(self, prefix: str, suffix: str = "") -> nn.Module:
        """The branch's module, named ``{prefix}_{kind}{suffix}`` (its parameter path, as the
        checkpoints have it: ``obj_conv5``, ``rel_mlp_o1``, ...)."""
        name = f"{prefix}_{self.kind}{suffix}"
        if self.kind == "conv5":
            return self.conv5.build(name)
        return RoIMLP(dims=self.mlp_dims, name=name)
