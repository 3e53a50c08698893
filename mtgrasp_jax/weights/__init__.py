"""Convert ImageNet ResNet weights (torchvision key names) to the Flax backbone and conv5 head.

CLI::

    python -m mtgrasp_jax.weights convert SRC --arch resnet101 --style caffe --out backbone.npz
    python -m mtgrasp_jax.weights info backbone.npz
    python -m mtgrasp_jax.weights import-authors CKPT.pth --out WORKDIR [--config FILE]

Modules, one job each:

* :mod:`.layout`: the archs, parts and collections, :class:`WeightsError`, the Flax variable
  shapes the weights must fill (:func:`model_shapes`), tree flattening;
* :mod:`.convert`: the torch key mapping, :func:`convert_state_dict`, :func:`read_state_dict`
  (``.pth`` / ``.pt`` with torch, or ``.npz`` with the same keys);
* :mod:`.store`: the converted ``.npz`` file (:func:`save_weights`, written atomically, and
  :func:`load_backbone_weights`, checked against the model's shapes);
* :mod:`.apply`: :func:`check_compatible` (arch and style against the config),
  :func:`apply_pretrained`, :func:`apply_pretrained_to_network`;
* :mod:`.authors`: the authors' all_in_one state dict (key map, BN folding, RPN and grasp
  output rewrites) -> the variables of ``configs/vmrd.py``'s network, NumPy only;
* :mod:`.authors_workdir`: ``import-authors``, that state dict -> a workdir (config.json and a
  checkpoint at step 0) for ``evaluate.py --ckpt`` and ``demo.py``;
* :mod:`.cli`: ``main`` of the command line.
"""

from mtgrasp_jax.weights.apply import (
    apply_pretrained,
    apply_pretrained_to_network,
    check_compatible,
    conv5_module_names,
)
from mtgrasp_jax.weights.authors import (
    authors_rules,
    convert_authors_state_dict,
    expected_authors_keys,
)
from mtgrasp_jax.weights.authors_workdir import import_authors
from mtgrasp_jax.weights.cli import main
from mtgrasp_jax.weights.convert import convert_state_dict, expected_torch_keys, read_state_dict
from mtgrasp_jax.weights.layout import (
    ARCHS,
    COLLECTIONS,
    PARTS,
    WeightsError,
    arch_depth,
    depth_arch,
    flatten_tree,
    model_shapes,
    unflatten_tree,
)
from mtgrasp_jax.weights.store import FORMAT, META_PREFIX, load_backbone_weights, save_weights

__all__ = [
    "ARCHS", "COLLECTIONS", "FORMAT", "META_PREFIX", "PARTS", "WeightsError", "apply_pretrained",
    "apply_pretrained_to_network", "arch_depth", "authors_rules", "check_compatible",
    "conv5_module_names", "convert_authors_state_dict", "convert_state_dict", "depth_arch",
    "expected_authors_keys", "expected_torch_keys", "flatten_tree", "import_authors",
    "load_backbone_weights", "main", "model_shapes", "read_state_dict", "save_weights",
    "unflatten_tree",
]
