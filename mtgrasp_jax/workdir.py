"""A trained workdir as a model: its saved config, the network and a checkpoint's variables.

What the command lines and ``inference.Predictor.from_workdir`` load; the one place that knows
how training lays out a workdir (``config.json`` read by ``defaults.load_saved_config``,
``checkpoints/`` written by ``training.checkpoint.Checkpointer``).
"""

from __future__ import annotations

import jax
from jax.sharding import SingleDeviceSharding

from mtgrasp_jax.model.network import MultiTaskNet, build_model
from mtgrasp_jax.training.checkpoint import Checkpointer, load_config
from mtgrasp_jax.training.step import init_state


def restore_workdir(workdir, step: int | None = None) -> tuple[object, MultiTaskNet, dict]:
    """(config, model, variables) of ``workdir``'s latest checkpoint (or ``step``'s);
    variables = ``{"params": ..., "frozen": ...}``, on this process's first device (also for a
    checkpoint saved by several processes, and in each process of a multi-process run). The
    config's ``model.backbone_weights`` is cleared: the checkpoint holds every weight.
    ``training.checkpoint.CheckpointUnreadable`` when the step's files do not restore."""
    config = load_config(workdir)
    config.model.backbone_weights = ""
    model = build_model(config)
    local = SingleDeviceSharding(jax.local_devices()[0])
    abstract = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=local),
        jax.eval_shape(lambda: init_state(config, model, restoring=True)[0]))
    ckpt = Checkpointer(workdir, keep=config.train.keep_checkpoints)
    try:
        state, _ = ckpt.restore(abstract, step)
    finally:
        ckpt.close()
    return config, model, {"params": state.params, "frozen": state.frozen}
