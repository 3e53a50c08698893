"""The authors' all_in_one state dict -> the variables of ``configs/vmrd.py``'s network.

The authors: ZhangHanbo/Visual-Manipulation-Relationship-Network-Pytorch@a2f7b43,
``model/AllinOne.py`` class ``resnet`` (ResNet-101, 32 classes); their checkpoints hold
``Network.state_dict()`` under ``checkpoint['model']``. The ``pytorch0.4.0_oldversion`` branch
saves the same keys (without ``num_batches_tracked``); the later ``pytorch1.0`` branch other
names and another network, which :func:`later_format_problem` recognises and names.

This module is NumPy only: it is given the shapes of the network's variables (``{'params': tree,
'frozen': tree}`` with shape tuples as leaves; :mod:`.authors_workdir` takes them from the network
itself) and derives from them the authors' key set and shapes (:func:`authors_rules`), so a
smaller network of the same layout (fewer blocks, narrower stages, other class and anchor counts)
has the matching smaller key set.

Key map (``j`` a block, ``n`` = 1, 2, 3; PyTorch layouts: conv OIHW, Linear (out, in)):

==========================================  ================================================
authors                                     project (``params`` unless said otherwise)
==========================================  ================================================
``VMRN_base.0``                             ``backbone/stem/conv1`` (OIHW -> HWIO)
``VMRN_base.1``                             ``frozen/backbone/stem/bn1``
``VMRN_base.{4,5,6}.j.conv{n}``             ``backbone/layer{1,2,3}/block_j/conv{n}``
``VMRN_base.{4,5,6}.j.bn{n}``               ``frozen/backbone/layer{1,2,3}/block_j/bn{n}``
``... .downsample.0`` / ``.downsample.1``   ``.../downsample_conv`` / ``frozen/.../downsample_bn``
``VMRN_obj_top.0.j.*``                      ``obj_conv5/layer4/block_j/*`` (as the backbone)
``VMRN_rel_top_{o1,o2,union}.0.j.*``        ``rel_conv5_{o1,o2,union}/layer4/block_j/*``
``VMRN_obj_rpn.RPN_Conv``                   ``rpn/conv``
``VMRN_obj_rpn.RPN_cls_score`` (2A)         ``rpn/cls`` (A): logit a = row A + a - row a
``VMRN_obj_rpn.RPN_bbox_pred``              ``rpn/box`` (same channel order 4a + d)
``VMRN_obj_cls_score`` / ``_bbox_pred``     ``object_head/cls`` / ``box`` (kernel = W.T)
``VMRN_rel_cls_score.fc{n}``                ``relation_head/fc{n-1}`` (n = 1, 2)
``VMRN_rel_cls_score.bn{n}``                ``relation_head/bn{n-1}`` (scale, bias; running
                                            statistics: ``frozen/relation_head/bn{n-1}``)
``VMRN_rel_cls_score.outlayer``             ``relation_head/cls``
``MGN_top.i.conv{n}``                       ``grasp_head/block{i}/conv{n}`` (bias-free)
``MGN_top.i.bn{n}``                         ``grasp_head/block{i}/bn{n}`` (as the relation BN)
``MGN_classifier.loc``                      ``grasp_head/reg``: anchors a -> k-1-a, dθ negated
``MGN_classifier.conf``                     ``grasp_head/cls``: anchors a -> k-1-a
==========================================  ================================================

BatchNorm weight, bias, running_mean, running_var are scale, bias, mean, var (eps 1e-5);
``*.num_batches_tracked`` is read by nobody (and absent from PyTorch 0.4.0 files). The heads'
BatchNorms (``model.grasp.trunk_norm = "eval_bn"``, ``model.relation.mlp_norm = "batch_norm"``,
``layers/batch_norm.py``) keep their trainable scale and bias in ``params`` and their statistics
in ``frozen``. The grasp head's anchors: the authors' angles (-67.5, -22.5, 22.5, 67.5)
count counter-clockwise on screen, the project's clockwise (``docs/conventions.md``), so the
authors' anchor a is the project's k - 1 - a and its dθ output changes sign (weights and bias).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from mtgrasp_jax.weights.layout import (
    Tree,
    WeightsError,
    flatten_tree,
    key_lists,
    unflatten_tree,
    value_problems,
)

AUTHORS = "ZhangHanbo/Visual-Manipulation-Relationship-Network-Pytorch@a2f7b43"

Shape = tuple[int, ...]
Leaf = tuple[str, tuple[str, ...]]   # (collection, path inside it)

# The project's conv5 copies and the authors' Sequential(layer4) that each one is.
CONV5_MODULES = {"obj_conv5": "VMRN_obj_top", "rel_conv5_o1": "VMRN_rel_top_o1",
                 "rel_conv5_o2": "VMRN_rel_top_o2", "rel_conv5_union": "VMRN_rel_top_union"}
_BN_LEAVES = (("scale", "weight"), ("bias", "bias"), ("mean", "running_mean"),
              ("var", "running_var"))
_BLOCK_MODULES = ("conv1", "bn1", "conv2", "bn2", "conv3", "bn3", "downsample_conv",
                  "downsample_bn")
_TORCH_MODULE = {"downsample_conv": "downsample.0", "downsample_bn": "downsample.1"}
# The stages of ``VMRN_base = Sequential(conv1, bn1, relu, maxpool, layer1, layer2, layer3)``.
_BASE_INDEX = {"conv1": 0, "bn1": 1, "layer1": 4, "layer2": 5, "layer3": 6}


@dataclass(frozen=True)
class Rule:
    """One conversion: the authors' keys ``sources`` ((key, PyTorch shape), in the order
    ``kind``'s transform takes them) -> the project's leaves ``targets`` ((leaf, shape), in the
    order it returns them). ``optional`` keys (``num_batches_tracked``) are accepted and unused."""

    kind: str
    sources: tuple[tuple[str, Shape], ...]
    targets: tuple[tuple[Leaf, Shape], ...]
    optional: tuple[str, ...] = field(default=())


# --------------------------------------------------------------------------- transforms


def _kernel(w: np.ndarray) -> np.ndarray:
    """Conv weight OIHW -> HWIO."""
    return np.transpose(w, (2, 3, 1, 0))


def _reverse_anchors(x: np.ndarray, per_anchor: int, negate: int | None) -> np.ndarray:
    """Output channels (k * per_anchor, ...) of anchor a -> those of anchor k - 1 - a, with
    channel ``negate`` of each anchor's ``per_anchor`` sign-flipped."""
    k = x.shape[0] // per_anchor
    y = np.array(x.reshape((k, per_anchor) + x.shape[1:])[::-1])
    if negate is not None:
        y[:, negate] = -y[:, negate]
    return y.reshape(x.shape)


def _t_conv(w):
    return [_kernel(w)]


def _t_bn(gamma, beta, mean, var):
    return [gamma, beta, mean, var]


def _t_conv_bias(w, b):
    return [_kernel(w), b]


def _t_rpn_cls(w, b):
    a = w.shape[0] // 2  # rows 0..A-1 background, A..2A-1 foreground of anchor a
    return [_kernel(w[a:] - w[:a]), b[a:] - b[:a]]


def _t_dense(w, b):
    return [np.transpose(w), b]


def _t_grasp_reg(w, b):  # (x, y, w, h, theta) per anchor: theta is channel 4
    return [_kernel(_reverse_anchors(w, 5, 4)), _reverse_anchors(b, 5, 4)]


def _t_grasp_cls(w, b):  # (not graspable, graspable) per anchor
    return [_kernel(_reverse_anchors(w, 2, None)), _reverse_anchors(b, 2, None)]


TRANSFORMS: dict[str, Callable[..., list]] = {
    "conv": _t_conv, "bn": _t_bn, "conv_bias": _t_conv_bias, "rpn_cls": _t_rpn_cls,
    "dense": _t_dense,
    "grasp_reg": _t_grasp_reg, "grasp_cls": _t_grasp_cls,
}


# --------------------------------------------------------------------------- the key map


def _oihw(hwio: Shape) -> Shape:
    kh, kw, ci, co = hwio
    return (co, ci, kh, kw)


def _bn_keys(module: str, c: int) -> tuple[list[tuple[str, Shape]], tuple[str, ...]]:
    return ([(f"{module}.{t}", (c,)) for _, t in _BN_LEAVES],
            (f"{module}.num_batches_tracked",))


class _Tree:
    """The network's variables (``{(collection, path): shape}``) and which ones rules took."""

    def __init__(self, shapes: Mapping[str, Tree]):
        self.flat = {(c, p): tuple(s) for c, t in shapes.items()
                     for p, s in flatten_tree(t).items()}
        self.taken: set[Leaf] = set()
        self.problems: list[str] = []

    def take(self, coll: str, *path: str) -> Shape | None:
        leaf = (coll, tuple(path))
        if leaf not in self.flat:
            self.problems.append(f"the network has no {'/'.join((coll,) + tuple(path))}")
            return None
        self.taken.add(leaf)
        return self.flat[leaf]

    def modules(self, top: str) -> dict[tuple[str, ...], dict[str, dict[str, Shape]]]:
        """Module paths under ``top`` (without ``top``) -> {collection: {leaf name: shape}}."""
        out: dict[tuple[str, ...], dict[str, dict[str, Shape]]] = {}
        for (coll, path), shape in self.flat.items():
            if path[0] == top:
                out.setdefault(path[1:-1], {}).setdefault(coll, {})[path[-1]] = shape
        return out


def _block_order(mod: tuple[str, ...]) -> tuple:
    """Sort key of a ResNet module path, the authors' state-dict order."""
    nums = [int(m.group(1)) if (m := re.fullmatch(r"(?:layer|block_?)(\d+)", p)) else -1
            for p in mod[:-1]]
    return (*nums, _BLOCK_MODULES.index(mod[-1]) if mod[-1] in _BLOCK_MODULES else 99, mod)


def _resnet_rules(tree: _Tree, top: str, torch_name: Callable[[tuple[str, ...]], str | None]
                  ) -> list[Rule]:
    """Bias-free convs and frozen BatchNorms of one ResNet module (the backbone, a conv5 copy)."""
    rules = []
    for mod, colls in sorted(tree.modules(top).items(), key=lambda kv: _block_order(kv[0])):
        name = torch_name(mod)
        where = "/".join((top,) + mod)
        if name is None:
            tree.problems.append(f"{where}: not a module of the authors' ResNet")
            continue
        if set(colls) == {"params"} and set(colls["params"]) == {"kernel"}:
            shape = tree.take("params", top, *mod, "kernel")
            rules.append(Rule("conv", ((f"{name}.weight", _oihw(shape)),),
                              ((("params", (top, *mod, "kernel")), shape),)))
        elif set(colls) == {"frozen"} and set(colls["frozen"]) == {s for s, _ in _BN_LEAVES}:
            shapes = [tree.take("frozen", top, *mod, s) for s, _ in _BN_LEAVES]
            keys, opt = _bn_keys(name, shapes[0][0])
            rules.append(Rule("bn", tuple(keys), tuple(
                (("frozen", (top, *mod, s)), sh)
                for (s, _), sh in zip(_BN_LEAVES, shapes, strict=True)), opt))
        else:
            tree.problems.append(
                f"{where}: variables {sorted(f'{c}/{k}' for c in colls for k in colls[c])}, "
                "not a bias-free conv or a frozen BatchNorm (model.backbone.norm must be "
                "'frozen_bn')")
    return rules


def _base_name(mod: tuple[str, ...]) -> str | None:
    if mod in (("stem", "conv1"), ("stem", "bn1")):
        return f"VMRN_base.{_BASE_INDEX[mod[1]]}"
    if (len(mod) == 3 and mod[0] in _BASE_INDEX and mod[0].startswith("layer")
            and re.fullmatch(r"block_\d+", mod[1]) and mod[2] in _BLOCK_MODULES):
        j = mod[1].removeprefix("block_")
        return f"VMRN_base.{_BASE_INDEX[mod[0]]}.{j}.{_TORCH_MODULE.get(mod[2], mod[2])}"
    return None


def _conv5_name(seq: str) -> Callable[[tuple[str, ...]], str | None]:
    def name(mod: tuple[str, ...]) -> str | None:
        if (len(mod) == 3 and mod[0] == "layer4" and re.fullmatch(r"block_\d+", mod[1])
                and mod[2] in _BLOCK_MODULES):
            j = mod[1].removeprefix("block_")
            return f"{seq}.0.{j}.{_TORCH_MODULE.get(mod[2], mod[2])}"
        return None

    return name


def _biased(tree: _Tree, kind: str, key: str, path: tuple[str, ...], conv: bool) -> Rule | None:
    """A layer with kernel + bias at ``params/path`` from the authors' ``key.weight`` and
    ``key.bias``."""
    k = tree.take("params", *path, "kernel")
    b = tree.take("params", *path, "bias")
    if k is None or b is None:
        return None
    w_shape = _oihw(k) if conv else (k[1], k[0])
    if kind == "rpn_cls":
        w_shape = (2 * w_shape[0],) + w_shape[1:]
    return Rule(kind, ((f"{key}.weight", w_shape), (f"{key}.bias", (w_shape[0],))),
                ((("params", path + ("kernel",)), k), (("params", path + ("bias",)), b)))


def _bias_free_conv(tree: _Tree, key: str, path: tuple[str, ...]) -> Rule | None:
    k = tree.take("params", *path, "kernel")
    if k is None:
        return None
    return Rule("conv", ((f"{key}.weight", _oihw(k)),), ((("params", path + ("kernel",)), k),))


# A head's BatchNorm (layers/batch_norm.py): trainable scale / bias, statistics in "frozen".
_HEAD_BN_LEAVES = (("params", "scale"), ("params", "bias"), ("frozen", "mean"),
                   ("frozen", "var"))


def _head_bn(tree: _Tree, key: str, path: tuple[str, ...], option: str) -> Rule | None:
    """The authors' BatchNorm ``key`` -> the head's BatchNorm at ``path`` (``option``: the
    config value that gives the network one, named when it has none)."""
    if not any(p == path + (n,) for (_, p) in tree.flat for _, n in _HEAD_BN_LEAVES):
        tree.problems.append(f"the network has no {'/'.join(path)} (the authors' {key}): "
                             f"{option}")
        return None
    shapes = [tree.take(c, *path, n) for c, n in _HEAD_BN_LEAVES]
    if any(s is None for s in shapes):
        return None
    keys, optional = _bn_keys(key, shapes[0][0])
    return Rule("bn", tuple(keys), tuple(((c, path + (n,)), s) for (c, n), s
                                         in zip(_HEAD_BN_LEAVES, shapes, strict=True)), optional)


def _names(tree: _Tree, top: str) -> set[str]:
    return {p[1] for (c, p) in tree.flat if p[0] == top and len(p) > 1}


def authors_rules(shapes: Mapping[str, Tree]) -> list[Rule]:
    """The conversion rules, in the authors' state-dict order, for a network with variables of
    ``shapes`` (``{'params': tree, 'frozen': tree}`` of shape tuples).

    Raises WeightsError naming every variable of the network that no key of the authors'
    network fills (another head or option than ``configs/vmrd.py``'s) and every module the
    authors' network has that the network lacks.
    """
    tree = _Tree(shapes)
    rules: list[Rule] = []
    add = lambda r: r is not None and rules.append(r)  # noqa: E731

    rules += _resnet_rules(tree, "backbone", _base_name)
    rpn = "VMRN_obj_rpn"
    add(_biased(tree, "conv_bias", f"{rpn}.RPN_Conv", ("rpn", "conv"), conv=True))
    add(_biased(tree, "rpn_cls", f"{rpn}.RPN_cls_score", ("rpn", "cls"), conv=True))
    add(_biased(tree, "conv_bias", f"{rpn}.RPN_bbox_pred", ("rpn", "box"), conv=True))
    for ours, seq in CONV5_MODULES.items():
        if any(p[0] == ours for _, p in tree.flat):
            rules += _resnet_rules(tree, ours, _conv5_name(seq))
        else:
            tree.problems.append(f"the network has no {ours} (the authors' {seq}): "
                                 "model.roi.head and model.relation.head must be 'conv5'")
    add(_biased(tree, "dense", "VMRN_obj_cls_score", ("object_head", "cls"), conv=False))
    add(_biased(tree, "dense", "VMRN_obj_bbox_pred", ("object_head", "box"), conv=False))

    rel = "VMRN_rel_cls_score"
    fcs = sorted((n for n in _names(tree, "relation_head") if re.fullmatch(r"fc\d+", n)),
                 key=lambda n: int(n[2:]))
    if fcs != ["fc0", "fc1"]:
        tree.problems.append(
            f"the relation head has {len(fcs)} hidden layers, the authors' MLP 2 (fc1 + bn1, "
            "fc2 + bn2): model.relation.hidden must have two widths")
    for i, fc in enumerate(fcs[:2]):
        add(_biased(tree, "dense", f"{rel}.fc{i + 1}", ("relation_head", fc), conv=False))
        add(_head_bn(tree, f"{rel}.bn{i + 1}", ("relation_head", f"bn{i}"),
                     "model.relation.mlp_norm must be 'batch_norm'"))
    add(_biased(tree, "dense", f"{rel}.outlayer", ("relation_head", "cls"), conv=False))

    blocks = sorted((n for n in _names(tree, "grasp_head") if re.fullmatch(r"block\d+", n)),
                    key=lambda n: int(n[5:]))
    for blk in blocks:
        i = blk.removeprefix("block")
        for n in (1, 2, 3):
            add(_bias_free_conv(tree, f"MGN_top.{i}.conv{n}", ("grasp_head", blk, f"conv{n}")))
            add(_head_bn(tree, f"MGN_top.{i}.bn{n}", ("grasp_head", blk, f"bn{n}"),
                         "model.grasp.trunk_norm must be 'eval_bn'"))
    add(_biased(tree, "grasp_reg", "MGN_classifier.loc", ("grasp_head", "reg"), conv=True))
    add(_biased(tree, "grasp_cls", "MGN_classifier.conf", ("grasp_head", "cls"), conv=True))

    left: dict[str, int] = {}
    for leaf in tree.flat:
        if leaf not in tree.taken:
            name = "/".join((leaf[0],) + leaf[1][:2])
            left[name] = left.get(name, 0) + 1
    for name, n in sorted(left.items()):
        tree.problems.append(f"{name}: {n} variable(s) that nothing in the authors' network "
                             "fills")
    if tree.problems:
        raise WeightsError(
            "the config's network is not the authors' all_in_one layout (configs/vmrd.py's, "
            "with its ResNet depth, widths and head sizes free):\n  "
            + "\n  ".join(tree.problems))
    return rules


def expected_authors_keys(rules: list[Rule], optional: bool = False) -> dict[str, Shape]:
    """The authors' keys and PyTorch shapes the rules read, in their state-dict order
    (``optional``: with the ``num_batches_tracked`` entries, shape ())."""
    out: dict[str, Shape] = {}
    for r in rules:
        out.update(r.sources)
        if optional:
            out.update((k, ()) for k in r.optional)
    return out


# --------------------------------------------------------------------------- conversion


def _strip_module_prefix(state_dict: Mapping) -> dict:
    sd = dict(state_dict)
    if sd and all(str(k).startswith("module.") for k in sd):  # nn.DataParallel
        sd = {str(k)[len("module."):]: v for k, v in sd.items()}
    return sd


# The authors' later code (the pytorch1.0 branch: model/AllinOne.py class All_in_One, built from
# model/MGN.py, model/FasterRCNN.py, model/Detectors.py, model/basenet/resnet.py) saves the same
# parts under other module names, and computes another forward pass with them.
LATER_CODE = "the authors' later code (their pytorch1.0 branch)"
_LATER_PREFIXES = ("FeatExt.", "RCNN_rpn.", "RCNN_cls_score.", "RCNN_bbox_pred.",
                   "FCGN_classifier.")
_PAPER_PREFIXES = ("VMRN_base.", "VMRN_obj_top.", "VMRN_obj_rpn.", "VMRN_obj_cls_score.",
                   "MGN_classifier.")


def later_format_problem(state_dict: Mapping, source: str = "the checkpoint") -> str | None:
    """One line when ``state_dict`` is a checkpoint of the authors' later code (keys under
    ``FeatExt.`` / ``RCNN_rpn.`` / ``RCNN_cls_score.`` / ``RCNN_bbox_pred.`` /
    ``FCGN_classifier.`` and none of the paper-era names), saying which code it comes from
    and what differs from the paper-era format that this module reads; None otherwise.

    The paper-era format is that of a2f7b43 and of the ``pytorch0.4.0_oldversion`` branch
    (the same module names; the latter's PyTorch 0.4.0 files have no ``num_batches_tracked``).
    The later format: ``FeatExt.conv1`` / ``bn1`` / ``layer1``-``layer3`` for ``VMRN_base.*``
    and ``FeatExt.layer4`` (the object head's conv5) for ``VMRN_obj_top.0.*``; ``RCNN_rpn``,
    ``RCNN_cls_score``, ``RCNN_bbox_pred``, ``FCGN_classifier`` for ``VMRN_obj_rpn``,
    ``VMRN_obj_cls_score``, ``VMRN_obj_bbox_pred``, ``MGN_classifier``;
    ``VMRN_rel_top_*.<block>`` (a copy of layer4) for ``VMRN_rel_top_*.0.<block>``; an unused
    ``FeatExt.fc`` (ImageNet classifier). Its forward pass differs too: conv5 at stride 1
    (7 x 7 RoI features stay 7 x 7), maskrcnn-benchmark's RoIAlign 7 x 7 averaged 2 x 2 to 6 x 6
    (so 6 x 6 x 4 = 144 grasp anchors per RoI, not 196), both directions of each object pair
    averaged, 600-pixel input."""
    keys = [str(k) for k in _strip_module_prefix(state_dict)]
    if any(k.startswith(_PAPER_PREFIXES) for k in keys):
        return None
    later = [k for k in keys if k.startswith(_LATER_PREFIXES)]
    if not later:
        return None
    return (f"{source} is a checkpoint of {LATER_CODE}, not of the paper-era code that "
            "import-authors reads (a2f7b43 and the pytorch0.4.0_oldversion branch): its keys "
            "are FeatExt.conv1/bn1/layer1-layer4 where the paper-era files have VMRN_base.* and "
            "VMRN_obj_top.0.*, RCNN_rpn, RCNN_cls_score, RCNN_bbox_pred and FCGN_classifier "
            "for VMRN_obj_rpn, VMRN_obj_cls_score, VMRN_obj_bbox_pred and MGN_classifier, "
            "VMRN_rel_top_*.<block> with one Sequential level fewer, and an unused FeatExt.fc; "
            "and its network computes another forward pass (conv5 at stride 1, maskrcnn "
            "RoIAlign 7x7 averaged to 6x6 so 144 grasp anchors per RoI, both relation "
            "directions averaged, 600-pixel input): no config of the project computes it (its "
            "RoI pooling has no maskrcnn 7x7 averaged to 6x6 mode)")


CLASS_KEY = "VMRN_obj_cls_score.weight"
# The keys whose shapes follow the number of classes.
CLASS_KEYS = (CLASS_KEY, "VMRN_obj_cls_score.bias", "VMRN_obj_bbox_pred.weight",
              "VMRN_obj_bbox_pred.bias")


def convert_authors_state_dict(state_dict: Mapping, rules: list[Rule], *,
                               source: str = "the checkpoint", classes: str = "the config's"
                               ) -> dict[str, Tree]:
    """The authors' state dict -> ``{'params': tree, 'frozen': tree}`` (float32 NumPy) for the
    network of ``rules`` (:func:`authors_rules`).

    Raises one WeightsError, one line, that says first whether the number of classes (the
    rows of ``VMRN_obj_cls_score.weight``) differs from the network's (``classes`` names the
    config's class list in the message; the object head's keys are then not counted again),
    then counts the missing, unexpected and mis-shaped keys and names the first three of each
    (:func:`.layout.key_lists`), and the keys with bad values (:func:`.layout.value_problems`:
    not floating point, non-finite, negative running variances). A checkpoint of the
    authors' later code is refused first (:func:`later_format_problem`).
    """
    if (later := later_format_problem(state_dict, source)) is not None:
        raise WeightsError(later)
    sd = _strip_module_prefix(state_dict)
    expected = expected_authors_keys(rules)
    optional = {k for r in rules for k in r.optional}
    want = expected.get(CLASS_KEY)
    have = np.shape(sd[CLASS_KEY]) if CLASS_KEY in sd else None
    classes_differ = want is not None and have is not None and len(have) == 2 and \
        have[0] != want[0]

    missing, shapes, present = [], [], []
    arrays: dict[str, np.ndarray] = {}
    for key, shape in expected.items():
        if key not in sd:
            missing.append(f"{key} (expected shape {shape})")
            continue
        arr = np.asarray(sd[key])
        if tuple(arr.shape) != shape:
            if not (classes_differ and key in CLASS_KEYS):  # said once, below
                shapes.append(f"{key}: expected {shape}, found {tuple(arr.shape)}")
            continue
        present.append((key, arr))
        if arr.dtype.kind == "f":
            arrays[key] = arr.astype(np.float32)
    values = value_problems(present)
    unexpected = sorted(str(k) for k in sd if k not in expected and k not in optional)
    lines = []
    if classes_differ:
        lines.append(
            f"{source} has {have[0]} classes ({CLASS_KEY} has {have[0]} rows, background "
            f"included); {classes} class list has {want[0]}: give a config whose data.classes "
            f"has {have[0]} (--config FILE)")
    if missing or unexpected or shapes:
        counts = [f"{len(v)} {t}" for v, t in ((missing, "missing"), (unexpected, "unexpected"),
                                              (shapes, "mis-shaped")) if v]
        lines.append(("also, it" if lines else source)
                     + " does not fit the config's network (the authors' all_in_one state "
                     f"dict, {len(expected)} keys): " + ", ".join(counts) + " key(s); "
                     + key_lists(("missing", missing), ("unexpected", unexpected),
                                 ("wrong shape", shapes))
                     + "".join(f"; {v}" for v in values))
    elif values:
        lines.append(("also, it: " if lines else f"{source}: ") + "; ".join(values))
    if lines:
        raise WeightsError("; ".join(lines))

    flat: dict[Leaf, np.ndarray] = {}
    for r in rules:
        outs = TRANSFORMS[r.kind](*(arrays[k] for k, _ in r.sources))
        for (leaf, shape), v in zip(r.targets, outs, strict=True):
            v = np.ascontiguousarray(v, dtype=np.float32)
            if v.shape != shape:  # a bug of this module, not of the file
                raise AssertionError(f"{leaf}: made {v.shape}, expected {shape}")
            flat[leaf] = v
    out: dict[str, Tree] = {}
    for (coll, path), v in flat.items():
        out.setdefault(coll, {})[path] = v
    return {c: unflatten_tree(f) for c, f in out.items()}
