"""The train state: a plain pytree (checkpointable with orbax, shardable, donatable)."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax


@flax.struct.dataclass
class TrainState:
    """step: int32 scalar; params: trainable ``params`` collection; frozen: the ``frozen``
    collection (BatchNorm statistics: fixed ones, and the relation MLP's running statistics
    that the train step updates); opt_state: optax state; rng: PRNG key data."""

    step: jax.Array
    params: Any
    frozen: Any
    opt_state: Any
    rng: jax.Array

    @property
    def variables(self):
        return {"params": self.params, "frozen": self.frozen}
