"""``import-authors``: the authors' all_in_one checkpoint -> a workdir of the config's network.

The workdir is what training leaves (``mtgrasp_jax/train_state/checkpoint.py``): ``config.json``
and an orbax checkpoint at step 0 whose ``params`` and ``frozen`` are the converted weights
(:mod:`.authors`), with the optimizer state of a fresh start; ``evaluate.py --ckpt``, ``demo.py
--ckpt`` and ``inference.Predictor.from_workdir`` read it (``mtgrasp_jax.workdir``). Beside them
``imported.json`` records the source. The folder is built beside the destination and moved into
place whole (``mtgrasp_jax.atomic``).
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from mtgrasp_jax.weights.authors import (
    AUTHORS,
    authors_rules,
    convert_authors_state_dict,
    expected_authors_keys,
    later_format_problem,
)
from mtgrasp_jax.weights.convert import read_state_dict
from mtgrasp_jax.weights.layout import WeightsError, flatten_tree

DEFAULT_CONFIG = "configs/vmrd.py"
IMPORT_FORMAT = "mtgrasp_jax.authors_import/1"

# Config values that do not change the variables' shapes but make the network compute another
# function than the authors' with their weights (docs/architecture.md).
AUTHORS_VALUES = {
    "model.box_convention": "py_faster_rcnn",
    "model.relation.pool_mode": "pool",
    "model.backbone.stem_pool": "caffe",
    "model.backbone.conv5_stride": 2,
    "model.roi.pool_mode": "align_avg",
    "model.roi.box_stds": (0.1, 0.1, 0.2, 0.2),
    "model.rpn.base_size": 16,
    "model.rpn.scales": (8, 16, 32),
    "model.rpn.ratios": (0.33, 0.5, 1.0, 2.0, 3.0),
    "model.grasp.anchor_size": 12.0,
    "model.grasp.std": 0.4,
}


def load_config_file(path: str | os.PathLike | None):
    """The config of ``path``: a ``.py`` file with ``get_config()`` (as ``configs/*.py``) or a
    saved ``config.json`` (or a workdir holding one); ``None``: ``defaults.paper_config()``
    (``configs/vmrd.py``'s network; without its training rules of the authors' code, e.g.
    ``train.bias_lr_factor``)."""
    from mtgrasp_jax.defaults import load_saved_config, paper_config

    if path is None:
        return paper_config()
    p = Path(path)
    if not p.exists():
        raise WeightsError(f"no such config file: {p}")
    if p.suffix == ".py":
        from mtgrasp_jax.config_file import ConfigFileError
        from mtgrasp_jax.config_file import load_config_file as load

        try:
            return load(str(p), flag=f"--config {p}")
        except ConfigFileError as e:  # one line naming the file (and its line)
            raise WeightsError(str(e)) from None
    try:
        return load_saved_config(p)
    except (OSError, ValueError) as e:
        raise WeightsError(str(e)) from e


def check_config(config) -> list[str]:
    """WeightsError for a config whose network cannot take the authors' weights (the shapes
    are checked by :func:`.authors.authors_rules`); the list of notes on the values that make
    it compute something else with them."""
    m = config.model
    problems = []
    if m.backbone.style != "caffe":
        problems.append(f"model.backbone.style = {m.backbone.style!r}: the authors' ResNet is "
                        "caffe-style (stride on the 1x1, BGR minus the caffe means)")
    if m.backbone.norm != "frozen_bn":
        problems.append(f"model.backbone.norm = {m.backbone.norm!r}: the authors' ResNets "
                        "have BatchNorm ('frozen_bn')")
    for section in ("roi", "relation"):
        if m[section].head != "conv5":
            problems.append(f"model.{section}.head = {m[section].head!r}: the authors' heads "
                            "are conv5 copies ('conv5')")
    if problems:
        raise WeightsError("the config cannot take the authors' weights: "
                           + "; ".join(problems))
    notes = []
    for key, want in AUTHORS_VALUES.items():
        node = config
        for k in key.split("."):
            node = node[k]
        have = tuple(node) if isinstance(node, (list, tuple)) else node
        if have != want:
            notes.append(f"{key} = {have!r} (the authors': {want!r}): the network computes "
                         "another function than theirs with their weights")
    return notes


def abstract_state(config, model):
    """``jax.eval_shape`` of ``train_state.state.new_state``: the TrainState's structure,
    shapes and dtypes, nothing computed."""
    import jax

    from mtgrasp_jax.train_state.state import new_state

    return jax.eval_shape(lambda: new_state(config, model)[0])


def variable_shapes(state) -> dict:
    """``{'params': tree, 'frozen': tree}`` of shape tuples of a (abstract) TrainState."""
    import jax

    return {c: jax.tree.map(lambda x: tuple(x.shape), getattr(state, c))
            for c in ("params", "frozen")}


def network_rules(config):
    """(model, abstract state, conversion rules) of the config's network."""
    from mtgrasp_jax.model.network import build_model

    model = build_model(config)
    abstract = abstract_state(config, model)
    return model, abstract, authors_rules(variable_shapes(abstract))


def _read(src: str) -> dict[str, np.ndarray]:
    try:
        return read_state_dict(src)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        if isinstance(e, WeightsError):
            raise
        raise WeightsError(f"{src}: cannot read it ({type(e).__name__}: "
                           f"{(str(e).strip().splitlines() or [''])[0]})") from e


def build_state(config, abstract, converted):
    """The TrainState at step 0 holding ``converted`` (``{'params', 'frozen'}`` NumPy trees):
    each leaf cast to the abstract state's dtype, the optimizer state of a fresh start
    (``train_state.optimizer.make_optimizer`` on these params), the rng of ``new_state``."""
    import jax
    import jax.numpy as jnp

    from mtgrasp_jax.train_state.optimizer import make_optimizer
    from mtgrasp_jax.train_state.state import TrainState

    trees = {}
    for coll in ("params", "frozen"):
        want = getattr(abstract, coll)
        have = converted.get(coll, {})
        fw, fh = flatten_tree(want), flatten_tree(have)
        if set(fw) != set(fh) or any(tuple(fw[p].shape) != fh[p].shape for p in fw):
            raise AssertionError(f"converted {coll} do not match the network's")  # a bug
        trees[coll] = jax.tree.map(lambda a, v: jnp.asarray(v, dtype=a.dtype), dict(want),
                                   have)
    tx = make_optimizer(trees["params"], config.train, config.model.backbone.frozen_stages)
    opt_state = tx.init(trees["params"])
    if jax.tree.structure(opt_state) != jax.tree.structure(abstract.opt_state):
        raise AssertionError("optimizer state does not match new_state's")  # a bug
    rng = jax.random.split(jax.random.PRNGKey(config.seed), 3)[2]  # as new_state
    return TrainState(step=jnp.zeros((), jnp.int32), params=trees["params"],
                      frozen=trees["frozen"], opt_state=opt_state, rng=rng)


# What an import leaves in its workdir (and nothing else): --force replaces only such a folder.
IMPORT_ENTRIES = {"config.json", "checkpoints", "imported.json"}


def not_an_earlier_import(folder: Path) -> str | None:
    """Why ``folder`` is not a workdir that :func:`import_authors` wrote and nothing changed
    since (a phrase), or None when it is one: ``imported.json`` of this format, no entries
    but :data:`IMPORT_ENTRIES`, no checkpoint but step 0 (a training run resumed there adds
    others)."""
    import json

    from mtgrasp_jax.atomic import foreign_entries

    try:
        info = json.loads((folder / "imported.json").read_text())
    except (OSError, ValueError):
        return "no imported.json"
    if not isinstance(info, dict) or info.get("format") != IMPORT_FORMAT:
        return "its imported.json is not this importer's"
    if (why := foreign_entries(folder, lambda name: name in IMPORT_ENTRIES)) is not None:
        return why
    ckpts = folder / "checkpoints"
    if ckpts.is_dir() and (why := foreign_entries(ckpts, lambda name: name == "0")) is not None:
        return f"checkpoints/ {why}"
    return None


def earlier_import(folder: Path) -> bool:
    """Whether ``folder`` is an earlier import, unchanged (:func:`not_an_earlier_import`)."""
    return Path(folder).is_dir() and not_an_earlier_import(Path(folder)) is None


def out_problem(out: str | os.PathLike, force: bool = False) -> str | None:
    """Why ``out`` cannot become the imported workdir (one line), or None: the rule of every
    command that writes a folder (``atomic.output_folder_problem``: a new or empty folder, or
    one this command made before; never a file, a training workdir, a dataset root or a folder
    of other content), and an earlier import (:func:`not_an_earlier_import`) is replaced only
    with ``force``."""
    from mtgrasp_jax.atomic import output_folder_problem

    if (problem := output_folder_problem(out, not_an_earlier_import, "import")):
        return problem
    p = Path(out)
    if p.is_dir() and any(p.iterdir()) and not force:
        return (f"--out {out}: holds an earlier import (exists and is not an empty folder); "
                "pass --force to replace it")
    return None


def import_authors(src: str | os.PathLike, out: str | os.PathLike, config=None, *,
                   config_name: str = DEFAULT_CONFIG, force: bool = False) -> dict:
    """Convert the authors' all_in_one checkpoint ``src`` (``.pth``: ``checkpoint['model']``,
    needs torch; or an ``.npz`` of the same keys) into the workdir ``out`` for ``config``
    (default ``configs/vmrd.py``'s). ``out`` must not exist, or be an empty folder, or, with
    ``force``, an earlier import, which is then replaced whole (:func:`out_problem`). Returns
    a summary dict (also ``out/imported.json``).

    Raises WeightsError (the message names every problem) and leaves ``out`` untouched; a
    checkpoint of the authors' later code (their pytorch1.0 branch) is refused in one line
    (``authors.later_format_problem``) before the network is built.
    """
    from mtgrasp_jax.atomic import atomic_output_folder, write_json_atomic
    from mtgrasp_jax.labels import class_list_by_name
    from mtgrasp_jax.train_state.checkpoint import Checkpointer, save_config

    src, out = os.fspath(src), Path(out)
    if (problem := out_problem(out, force)) is not None:
        raise WeightsError(problem)
    if os.path.isdir(src):
        raise WeightsError(f"{src}: is a folder, not a checkpoint file")
    if not os.path.isfile(src):
        raise WeightsError(f"no such checkpoint file: {src}")
    if config is None:
        config = load_config_file(None)
    config = config.copy_and_resolve_references()
    config.model.backbone_weights = ""  # every weight comes from the checkpoint
    notes = check_config(config)
    state_dict = _read(src)
    if (later := later_format_problem(state_dict, src)) is not None:
        raise WeightsError(later)
    _, abstract, rules = network_rules(config)
    classes = config.data.classes
    converted = convert_authors_state_dict(
        state_dict, rules, source=src, classes=f"the config's ({config_name}) {classes!r}")
    state = build_state(config, abstract, converted)

    used = expected_authors_keys(rules)
    summary = {
        "format": IMPORT_FORMAT,
        "source": os.path.abspath(src),
        "authors": AUTHORS,
        "config": config_name,
        "classes": classes,
        "num_classes": len(class_list_by_name(classes)),
        "keys_read": len(used),
        "keys_ignored": len(state_dict) - len(used),  # the num_batches_tracked
        "numbers": int(sum(int(np.prod(s)) for s in used.values())),
        "step": 0,
        "notes": notes,
    }
    with atomic_output_folder(out, lambda: out_problem(out, force=True)) as tmp:
        os.chmod(tmp, 0o755)  # mkdtemp's 0700 -> a workdir's usual mode
        save_config(config, tmp)
        ckpt = Checkpointer(tmp, keep=config.train.keep_checkpoints)
        try:
            ckpt.save(0, state, {})
        finally:
            ckpt.close()
        write_json_atomic(Path(tmp) / "imported.json", summary)
    summary["workdir"] = str(out)
    return summary
