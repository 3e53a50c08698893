"""SGD with momentum (the paper; ``train.optimizer='adamw'`` for from-scratch models), a step
schedule, weight decay on kernels only, and frozen stages.

* lr (``train.lr_schedule``): ``"step"`` (the paper): ``lr * gamma ** floor(step / lr_step)``
  (divided by 10 every 20000 steps); ``"cosine"``: ``lr * 0.5 * (1 + cos(pi * t))`` with
  ``t = (step - warmup_steps) / (num_steps - warmup_steps)``, reaching 0 at ``num_steps`` (for
  short, fixed budgets, where the whole run is one decay); either after an optional linear
  warm-up from ``0.1 * lr`` over ``warmup_steps``;
* weight decay (added to the gradient before momentum, as PyTorch's SGD): on conv and dense
  kernels only; never on biases or BatchNorm scales (the backbone's BatchNorm statistics and
  affine terms are in the ``frozen`` collection and never reach the optimizer; the heads'
  BatchNorm scale and bias, ``layers/batch_norm.py``, are trained without decay);
* frozen stages: every parameter under ``backbone/<stage>`` for the configured stages gets a
  zero update (and the forward pass stops gradients there anyway);
* ``train.grad_clip`` > 0 clips by the global norm of the trained parameters' gradients,
  before weight decay and momentum.
"""

from __future__ import annotations

import jax
import optax


def learning_rate_schedule(train_cfg):
    """step (int array) -> learning rate, as the module docstring says."""
    kind = train_cfg.lr_schedule
    if kind == "step":
        steps = optax.exponential_decay(train_cfg.lr, transition_steps=train_cfg.lr_step,
                                        decay_rate=train_cfg.lr_gamma, staircase=True)
    elif kind == "cosine":
        warm_steps = max(int(train_cfg.warmup_steps), 0)
        span = int(train_cfg.num_steps) - warm_steps
        if span <= 0:
            raise ValueError(f"train.lr_schedule='cosine' needs num_steps ({train_cfg.num_steps})"
                             f" > warmup_steps ({train_cfg.warmup_steps})")
        cosine = optax.cosine_decay_schedule(train_cfg.lr, decay_steps=span)

        def steps(step):
            return cosine(jax.numpy.maximum(step - warm_steps, 0))
    else:
        raise ValueError(f"train.lr_schedule: expected 'step' or 'cosine', got {kind!r}")
    if train_cfg.warmup_steps <= 0:
        return steps
    warm = optax.linear_schedule(train_cfg.lr * 0.1, train_cfg.lr, train_cfg.warmup_steps)
    return lambda step: jax.numpy.where(step < train_cfg.warmup_steps, warm(step), steps(step))


def _path_names(path) -> tuple[str, ...]:
    return tuple(str(getattr(p, "key", p)) for p in path)


def frozen_mask(params, frozen_stages) -> object:
    """Pytree of bools: True for parameters of the frozen backbone stages."""
    stages = set(frozen_stages)

    def is_frozen(path, _):
        names = _path_names(path)
        return len(names) >= 2 and names[0] == "backbone" and names[1] in stages

    return jax.tree_util.tree_map_with_path(is_frozen, params)


def decay_mask(params) -> object:
    """Pytree of bools: True for kernels (weight decay), False for biases."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: _path_names(path)[-1] == "kernel", params)


def make_optimizer(params, train_cfg, frozen_stages) -> optax.GradientTransformation:
    parts = []
    if train_cfg.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(train_cfg.grad_clip))
    name = train_cfg.optimizer
    if name == "sgd":
        parts += [
            optax.add_decayed_weights(train_cfg.weight_decay, mask=decay_mask(params)),
            optax.sgd(learning_rate_schedule(train_cfg), momentum=train_cfg.momentum),
        ]
    elif name == "adamw":
        parts.append(optax.adamw(learning_rate_schedule(train_cfg),
                                 weight_decay=train_cfg.weight_decay, mask=decay_mask(params)))
    else:
        raise ValueError(f"train.optimizer: expected 'sgd' or 'adamw', got {name!r}")
    train_tx = optax.chain(*parts)
    labels = jax.tree_util.tree_map(lambda f: "frozen" if f else "train",
                                    frozen_mask(params, frozen_stages))
    return optax.multi_transform({"train": train_tx, "frozen": optax.set_to_zero()}, labels)
