"""Where a config's records come from: a local VMRD copy or the built-in synthetic scenes.

Both go through the same VMRD reader (docs/data.md); the synthetic scenes are generated on
first use into ``data.root`` (default ``cache/synthetic_default``) and reused afterwards.
``train.py`` generates them into a folder that does not exist yet only under ``cache/`` of the
working directory (``synthetic_root_problem``): a mistyped root elsewhere is refused rather than
filled with 3,300 images.
"""

from __future__ import annotations

import os
from pathlib import Path

from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.data.synthetic import ensure_dataset
from mtgrasp_jax.data.vmrd import VMRDReader
from mtgrasp_jax.labels import class_list_by_name

VMRD_HELP = (
    "VMRD is not downloaded by this project: get VMRD v2 from its authors (Xi'an Jiaotong "
    "University, the Visual Manipulation Relationship Dataset), unpack it so that ROOT holds "
    "Annotations/, JPEGImages/, Grasps/ and ImageSets/Main/, check it with "
    "`python -m mtgrasp_jax.data.vmrd check ROOT` and pass --config.data.root=ROOT"
)


DEFAULT_SYNTHETIC_ROOT = "cache/synthetic_default"
CACHE = "cache"          # a new synthetic root may be made under this folder of the cwd


class DataRootError(FileNotFoundError):
    pass


def configured_root(config) -> Path:
    """``data.root`` as configured (the default ``cache/synthetic_default`` for the built-in
    scenes when it is empty); nothing is checked or generated."""
    d = config.data
    if d.dataset == "synthetic":
        return Path(d.root or DEFAULT_SYNTHETIC_ROOT)
    return Path(d.root)


def synthetic_root_problem(config, cwd=None) -> str | None:
    """Why ``train.py`` will not generate the built-in scenes into ``data.root``, or None.

    A root that exists is left to ``synthetic.ensure_dataset`` (an empty folder or scenes of
    this generator are fine, anything else is refused there). A root that does not exist is
    made only inside ``cache/`` of ``cwd`` (default: the working directory), where the default
    ``cache/synthetic_default`` lies; anywhere else a missing folder is most likely a mistyped
    path (or the path of a VMRD copy given with a synthetic config). Other datasets: None.
    """
    if config.data.dataset != "synthetic":
        return None
    root = configured_root(config)
    flag = f"--config.data.root={config.data.root}" if config.data.root else f"data.root {root}"
    if root.exists():
        return None if root.is_dir() else f"{flag}: is a file, not a folder"
    here = Path(cwd if cwd is not None else os.getcwd()).absolute()
    cache = Path(os.path.realpath(here / CACHE))
    target = Path(os.path.realpath(here / root))
    if target == cache or cache in target.parents:
        return None
    return (f"{flag}: no such folder; the built-in synthetic scenes are generated into a new "
            f"folder only under {CACHE}/ (the default is {DEFAULT_SYNTHETIC_ROOT}): to generate "
            "them elsewhere create the empty folder first, or give the folder of an existing "
            "dataset")


def data_source_name(config) -> str:
    """What ``data.root`` holds, for the log: ``"built-in synthetic scenes"``,
    ``"simulated scenes"`` (the simulator's manifest, ``sim/dataset.py``) or ``"VMRD"``."""
    from mtgrasp_jax.data.vmrd import default_class_list

    if config.data.dataset == "synthetic":
        return SOURCE_NAMES["synthetic"]
    return SOURCE_NAMES.get(default_class_list(configured_root(config)), "VMRD")


SOURCE_NAMES = {"synthetic": "built-in synthetic scenes", "sim": "simulated scenes",
                "vmrd": "VMRD"}


def class_list(config) -> tuple[str, ...]:
    """The class names (background first) named by ``config.data.classes``."""
    return class_list_by_name(config.data.classes)


def dataset_root(config) -> Path:
    """The VMRD-layout root of the config's data, generating the synthetic scenes if needed."""
    d = config.data
    if d.dataset == "synthetic":
        s = d.synthetic
        root = configured_root(config)
        ensure_dataset(root, num_train=s.num_train, num_test=s.num_test,
                       image_size=tuple(s.image_size), min_objects=s.min_objects,
                       max_objects=s.max_objects, seed=s.seed)
        return root
    if d.dataset != "vmrd":
        raise ValueError(f"config.data.dataset: expected 'vmrd' or 'synthetic', got {d.dataset!r}")
    if not d.root:
        raise DataRootError(f"config.data.root is not set. {VMRD_HELP}")
    root = Path(d.root)
    if not (root / "ImageSets" / "Main").is_dir():
        raise DataRootError(f"{root}: not a VMRD root (no ImageSets/Main/). {VMRD_HELP}")
    return root


def load_records(config, split: str) -> list[SceneRecord]:
    """All records of ``split`` ('trainval', 'test', ...) of the config's dataset, their
    relations read as ``data.relation_labels`` says (the training records; the evaluation
    reads mirrored ones and the one-sided matrices on its own, ``evaluation/``)."""
    reader = VMRDReader(dataset_root(config), classes=class_list(config),
                        strict=config.data.strict, relation_labels=config.data.relation_labels)
    return reader.read_split(split)
