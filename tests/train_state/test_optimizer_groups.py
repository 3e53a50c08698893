"""train.bias_lr_factor and train.decay_norm_scales: the authors' optimizer groups
(trainval_net.py at a2f7b43: every trained parameter whose name contains ``bias`` learns at
``lr * (DOUBLE_BIAS + 1)`` without decay, every other one at ``lr`` with ``WEIGHT_DECAY``;
PyTorch SGD with momentum) against the optimizer of train_state/optimizer.py, on the parameter
tree of a real tiny ``configs/vmrd.py`` network (tests/tiny_setup.py: caffe bottleneck ResNet,
conv5 heads, the grasp trunk's and the relation MLP's trained BatchNorm) with random values."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from tiny_setup import tiny_paper_config

from configs import get_config
from mtgrasp_jax.model.network import MultiTaskNet, build_model
from mtgrasp_jax.train_state.optimizer import make_optimizer
from mtgrasp_jax.train_state.state import dummy_batch

LR, WD, MOMENTUM = 0.01, 0.05, 0.9    # large enough that each rule shows clearly


@pytest.fixture(scope="module")
def paper_tree(tmp_path_factory):
    """(config, random params in the exact tree of the tiny paper network)."""
    c = tiny_paper_config(tmp_path_factory.mktemp("unused"))
    model = build_model(c)
    shapes = jax.eval_shape(functools.partial(model.init, method=MultiTaskNet.train_outputs),
                            jax.random.PRNGKey(0), dummy_batch(c, 1), jax.random.PRNGKey(1))
    rng = np.random.default_rng(5)
    params = jax.tree_util.tree_map(
        lambda s: jnp.asarray(rng.normal(size=s.shape), jnp.float32), shapes["params"])
    c.train.lr, c.train.weight_decay, c.train.momentum = LR, WD, MOMENTUM
    c.train.lr_schedule, c.train.lr_step, c.train.warmup_steps = "step", 10**6, 0
    c.train.grad_clip = 0.0
    return c, params


def _names(params):
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    return ["/".join(str(getattr(k, "key", k)) for k in path) for path, _ in flat]


def authors_groups(name, frozen_stages, double_bias=True, bias_decay=False):
    """Their grouping, written out for one parameter name: (lr, weight decay), or None for a
    parameter that does not train (requires_grad False: the frozen backbone stages)."""
    parts = name.split("/")
    if parts[0] == "backbone" and parts[1] in frozen_stages:
        return None
    if "bias" in parts[-1]:
        return LR * (double_bias + 1), (WD if bias_decay else 0.0)
    return LR, WD


def torch_sgd(params, grads_seq, groups):
    """PyTorch's SGD (0.4): d = g + wd p; buf = d at the first step, mu buf + d after;
    p -= lr buf; per leaf, float64."""
    p = [np.asarray(v, np.float64) for v in jax.tree_util.tree_leaves(params)]
    buf = [None] * len(p)
    for grads in grads_seq:
        for i, g in enumerate(jax.tree_util.tree_leaves(grads)):
            if groups[i] is None:
                continue
            lr, wd = groups[i]
            d = np.asarray(g, np.float64) + wd * p[i]
            buf[i] = d if buf[i] is None else MOMENTUM * buf[i] + d
            p[i] = p[i] - lr * buf[i]
    return p


def _run(tx, params, grads_seq):
    state = tx.init(params)
    p = params
    for grads in grads_seq:
        updates, state = tx.update(grads, state, p)
        p = optax.apply_updates(p, updates)
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(p)]


def test_the_tree_has_every_kind_of_leaf(paper_tree):
    c, params = paper_tree
    last = {n.rsplit("/", 1)[-1] for n in _names(params)}
    assert last == {"kernel", "bias", "scale"}
    names = _names(params)
    assert any(n.startswith("grasp_head/") and n.endswith("/scale") for n in names)
    assert any(n.startswith("relation_head/bn") and n.endswith("/scale") for n in names)
    assert any(n.startswith("backbone/stem/") for n in names)   # frozen, in the tree
    assert c.train.bias_lr_factor == 2.0 and c.train.decay_norm_scales is True


def test_learning_rate_and_decay_per_leaf(paper_tree):
    """Read each leaf's lr and decay off the optimizer: zero params and unit gradients give
    ``-lr``; zero gradients on the params give ``-lr * wd * p`` (one step, fresh state)."""
    c, params = paper_tree
    tx = make_optimizer(params, c.train, c.model.backbone.frozen_stages)
    ones = jax.tree_util.tree_map(jnp.ones_like, params)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    lr_upd, _ = tx.update(ones, tx.init(zeros), zeros)
    wd_upd, _ = tx.update(zeros, tx.init(params), params)
    for name, p, lu, wu in zip(_names(params), jax.tree_util.tree_leaves(params),
                               jax.tree_util.tree_leaves(lr_upd),
                               jax.tree_util.tree_leaves(wd_upd), strict=True):
        want = authors_groups(name, c.model.backbone.frozen_stages)
        lu, wu, p = np.asarray(lu, np.float64), np.asarray(wu, np.float64), np.asarray(p)
        if want is None:
            assert not lu.any() and not wu.any(), name
            continue
        lr, wd = want
        np.testing.assert_allclose(-lu, lr, rtol=1e-6, err_msg=name)
        np.testing.assert_allclose(-wu, lr * wd * p, rtol=1e-5, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("switched", ["on", "bias_lr_off", "norm_decay_off"])
def test_sgd_steps_match_their_groups(paper_tree, switched):
    """Three momentum steps on random gradients against PyTorch's update with their groups;
    with either rule switched off the result no longer matches (on the leaves it concerns)."""
    c, params = paper_tree
    cfg = c.train.copy_and_resolve_references()
    if switched == "bias_lr_off":
        cfg.bias_lr_factor = 1.0
    elif switched == "norm_decay_off":
        cfg.decay_norm_scales = False
    rng = np.random.default_rng(11)
    grads_seq = [jax.tree_util.tree_map(
        lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32), params) for _ in range(3)]
    names = _names(params)
    groups = [authors_groups(n, c.model.backbone.frozen_stages) for n in names]
    want = torch_sgd(params, grads_seq, groups)
    got = _run(make_optimizer(params, cfg, c.model.backbone.frozen_stages), params, grads_seq)
    concerned = {"on": (), "bias_lr_off": ("bias",), "norm_decay_off": ("scale",)}[switched]
    for name, g, w in zip(names, got, want, strict=True):
        if name.rsplit("/", 1)[-1] in concerned:
            assert not np.allclose(g, w, rtol=1e-6, atol=0), f"{switched}: {name} matches"
        else:
            np.testing.assert_allclose(g, w, rtol=2e-6, atol=1e-7, err_msg=name)


def test_synthetic_and_defaults_keep_their_groups():
    for name in ("synthetic", "sim"):
        t = get_config(name).train
        assert (t.bias_lr_factor, t.decay_norm_scales) == (1.0, False), name
    for name in ("vmrd", "vmrd_authors"):
        t = get_config(name).train
        assert (t.bias_lr_factor, t.decay_norm_scales) == (2.0, True), name

