"""train.optimizer: SGD with momentum and AdamW (train_state/optimizer.py) against a direct NumPy
transcription of their update rules, on random parameters and gradients over several steps:
global-norm clipping first, weight decay on kernels only, the lr schedule read at each step,
frozen backbone stages left untouched."""

import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from mtgrasp_jax.train_state.optimizer import learning_rate_schedule, make_optimizer


def _params(rng):
    return {
        "backbone": {"stem": {"kernel": rng.normal(size=(3, 3, 3, 4))},
                     "layer1": {"kernel": rng.normal(size=(4, 4)), "bias": rng.normal(size=4)}},
        "head": {"kernel": rng.normal(size=(5, 3)), "bias": rng.normal(size=3)},
    }


def _train_cfg(optimizer):
    return ml_collections.ConfigDict(dict(
        optimizer=optimizer, lr=0.05 if optimizer == "sgd" else 2e-3, momentum=0.9,
        weight_decay=0.01, lr_schedule="cosine", warmup_steps=2, num_steps=8, lr_step=100,
        lr_gamma=0.1, grad_clip=1.5, bias_lr_factor=1.0, decay_norm_scales=False))


def _reference(c, params, grads_seq, frozen=("stem",)):
    """The update rules written out leaf by leaf (float64)."""
    schedule = learning_rate_schedule(c)
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    names = [tuple(str(getattr(k, "key", k)) for k in path) for path, _ in flat]
    p = [np.asarray(v, np.float64) for _, v in flat]
    m = [np.zeros_like(v) for v in p]
    v2 = [np.zeros_like(v) for v in p]
    for t, grads in enumerate(grads_seq):
        g = [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(grads)]
        trained = [not (n[0] == "backbone" and n[1] in frozen) for n in names]
        # the norm is over the trained leaves (the frozen ones get no update at all)
        norm = math.sqrt(sum(float(np.sum(x * x)) for x, t_ in zip(g, trained, strict=True)
                             if t_))
        scale = min(1.0, c.grad_clip / norm)
        lr = float(schedule(t))  # the schedule has its own test (test_lr_schedule.py)
        for i, name in enumerate(names):
            if not trained[i]:
                continue
            gi = g[i] * scale
            decay = c.weight_decay if name[-1] == "kernel" else 0.0
            if c.optimizer == "sgd":
                m[i] = c.momentum * m[i] + gi + decay * p[i]
                p[i] = p[i] - lr * m[i]
            else:
                m[i] = 0.9 * m[i] + 0.1 * gi
                v2[i] = 0.999 * v2[i] + 0.001 * gi * gi
                mh = m[i] / (1 - 0.9 ** (t + 1))
                vh = v2[i] / (1 - 0.999 ** (t + 1))
                p[i] = p[i] - lr * (mh / (np.sqrt(vh) + 1e-8) + decay * p[i])
    return jax.tree_util.tree_unflatten(treedef, p)


@pytest.mark.parametrize("optimizer", ["sgd", "adamw"])
def test_updates_match_the_written_out_rule(optimizer):
    rng = np.random.default_rng(3)
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), _params(rng))
    c = _train_cfg(optimizer)
    tx = make_optimizer(params, c, frozen_stages=("stem",))
    state = tx.init(params)
    grads_seq = [jax.tree_util.tree_map(lambda x: rng.normal(size=x.shape) * rng.uniform(0.2, 2),
                                        params) for _ in range(7)]
    p = params
    for grads in grads_seq:
        g32 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), grads)
        updates, state = tx.update(g32, state, p)
        p = optax.apply_updates(p, updates)
    ref = _reference(c, params, grads_seq)
    for got, want in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(ref),
                         strict=True):
        np.testing.assert_allclose(np.asarray(got), want, rtol=2e-5, atol=2e-6)
    # the frozen stage did not move; everything else did
    np.testing.assert_array_equal(np.asarray(p["backbone"]["stem"]["kernel"]),
                                  np.asarray(params["backbone"]["stem"]["kernel"]))
    assert not np.allclose(np.asarray(p["head"]["bias"]), np.asarray(params["head"]["bias"]))


def test_unknown_optimizer_is_named():
    rng = np.random.default_rng(0)
    c = _train_cfg("sgd")
    c.optimizer = "lion"
    with pytest.raises(ValueError, match="train.optimizer: expected 'sgd' or 'adamw', got 'lion'"):
        make_optimizer(_params(rng), c, frozen_stages=())
