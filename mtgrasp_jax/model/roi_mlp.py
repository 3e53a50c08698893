"""The light RoI feature extractor of the synthetic default (``roi.head`` / ``relation.head``
= "mlp"; the paper's is the conv5 copy of ``model/resnet.ResNetConv5Head`` + spatial mean)."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp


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
