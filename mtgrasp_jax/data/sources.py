"""Where a config's records come from: a local VMRD copy or the built-in synthetic scenes.

Both go through the same VMRD reader (docs/data.md); the synthetic scenes are generated on
first use into ``data.root`` (default ``cache/synthetic_default``) and reused afterwards.
"""

from __future__ import annotations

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


class DataRootError(FileNotFoundError):
    pass


def class_list(config) -> tuple[str, ...]:
    """The class names (background first) named by ``config.data.classes``."""
    return class_list_by_name(config.data.classes)


def dataset_root(config) -> Path:
    """The VMRD-layout root of the config's data, generating the synthetic scenes if needed."""
    d = config.data
    if d.dataset == "synthetic":
        s = d.synthetic
        root = Path(d.root or "cache/synthetic_default")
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
    """All records of ``split`` ('trainval', 'test', ...) of the config's dataset."""
    reader = VMRDReader(dataset_root(config), classes=class_list(config),
                        strict=config.data.strict)
    return reader.read_split(split)
