"""Orbax checkpoints of the train state and the data iterator, with the config beside them.

Layout of a workdir::

    DIR/config.json              the full config (``evaluate.py --ckpt DIR`` needs nothing else)
    DIR/checkpoints/<step>/      orbax: ``state`` (TrainState pytree), ``data`` (iterator state)
    DIR/metrics.jsonl            one JSON object per logged step (training/loop.py)

Orbax writes each step into a temporary directory and renames it when complete, so a process
killed mid-save leaves the previous checkpoint intact.
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import jax
import ml_collections
import orbax.checkpoint as ocp

from mtgrasp_jax.atomic import write_text_atomic
from mtgrasp_jax.defaults import load_saved_config


def _ignore(*report) -> None:
    pass


def quiet_third_party_errors() -> None:
    """After a command's error line: what orbax's and tensorstore's threads report while their
    abandoned reads wind down (through ``sys.unraisablehook``, ``threading.excepthook`` or, from
    C++ callbacks, ``sys.excepthook``; e.g. "Event loop is closed") is not printed. The hooks
    stay so: the command ends after its error."""
    sys.unraisablehook = threading.excepthook = sys.excepthook = _ignore


def save_config(config, workdir) -> None:
    """``workdir/config.json`` (atomically); read back with :func:`load_config`."""
    write_text_atomic(Path(workdir) / "config.json", config.to_json_best_effort(indent=2))


def load_config(workdir) -> ml_collections.ConfigDict:
    """The config saved by training in ``workdir``, on today's defaults
    (``defaults.load_saved_config``)."""
    return load_saved_config(workdir)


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
        self._check_shapes(step, abstract)
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore()))
        return out["state"], out["data"]

    def _check_shapes(self, step: int, abstract) -> None:
        """``ValueError`` before any array is read when the stored arrays of ``step`` do not
        have the shapes of ``abstract`` (a checkpoint of another network): orbax's own refusal
        comes after its reads started, whose threads then report errors of their own while the
        process ends. Unreadable metadata is left to the restore to report."""
        try:
            meta = ocp.StandardCheckpointHandler().metadata(self.directory / str(step) / "state")
        except Exception:   # noqa: BLE001 (the restore says what is wrong)
            return
        stored = {_path_key(p): tuple(leaf.shape) for p, leaf in
                  jax.tree_util.tree_flatten_with_path(getattr(meta, "item_metadata", meta))[0]
                  if getattr(leaf, "shape", None) is not None}
        for path, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]:
            key = _path_key(path)
            if key in stored and stored[key] != tuple(leaf.shape):
                raise ValueError(f"{'/'.join(key)}: Requested shape: {tuple(leaf.shape)} is not "
                                 f"compatible with the stored shape: {stored[key]}. (checkpoint "
                                 f"{self.directory / str(step)})")

    def close(self):
        self.manager.close()


def _path_key(path) -> tuple[str, ...]:
    """A pytree path as names, whatever its key types (a dataclass field, a dict key, an
    index), so that the stored tree and the state's compare."""
    out = []
    for k in path:
        for attr in ("name", "key", "idx"):
            if hasattr(k, attr):
                out.append(str(getattr(k, attr)))
                break
        else:
            out.append(str(k))
    return tuple(out)
