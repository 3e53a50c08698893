"""Orbax checkpoints of the train state and the data iterator, with the config beside them.

Layout of a workdir::

    DIR/config.json              the full config (``evaluate.py --ckpt DIR`` needs nothing else)
    DIR/checkpoints/<step>/      orbax: ``state`` (TrainState pytree), ``data`` (iterator state)
    DIR/metrics.jsonl            one JSON object per logged step (training/loop.py)

Orbax writes each step into a temporary directory and renames it when complete, so a process
killed mid-save leaves the previous checkpoint intact.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import ml_collections
import orbax.checkpoint as ocp


def save_config(config, workdir) -> None:
    path = Path(workdir) / "config.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(config.to_json_best_effort(indent=2))
    os.replace(tmp, path)


def load_config(workdir) -> ml_collections.ConfigDict:
    """The config saved by training in ``workdir`` (lists become tuples, as in the configs)."""
    path = Path(workdir) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no config.json; is {workdir} a training workdir?")

    def tuples(x):
        if isinstance(x, dict):
            return {k: tuples(v) for k, v in x.items()}
        if isinstance(x, list):
            return tuple(tuples(v) for v in x)
        return x

    return ml_collections.ConfigDict(tuples(json.loads(path.read_text())))


class Checkpointer:
    """Save every N steps, keep K; restore the latest (exact resume)."""

    def __init__(self, workdir, keep: int = 3):
        self.directory = Path(workdir).absolute() / "checkpoints"
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                                 enable_async_checkpointing=False),
            item_names=("state", "data"),
        )

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state, data_state: dict | None) -> None:
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(data_state or {})), force=True)
        self.manager.wait_until_finished()

    def restore(self, abstract_state, step: int | None = None):
        """Returns (state, data_state) of ``step`` (default: latest). ``abstract_state``: a
        pytree of the target structure (arrays or ``jax.ShapeDtypeStruct`` with shardings)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"{self.directory}: no checkpoint")
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, abstract_state)
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore()))
        return out["state"], out["data"]

    def close(self):
        self.manager.close()
