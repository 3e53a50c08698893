"""SGD with momentum (the paper; ``train.optimizer='adamw'`` for from-scratch models), a step
schedule, weight decay on kernels (and optionally norm scales), a bias learning-rate factor,
and frozen stages.

* lr (``train.lr_schedule``): ``"step"`` (the paper): ``lr * gamma ** floor(step / lr_step)``
  (divided by 10 every 20000 steps); ``"multistep"``: ``lr * gamma ** k`` with ``k`` the number
  of ``train.lr_boundaries`` that are ``<= step`` (the authors' yml: ``(200001, 400002)``; step
  is the 0-based index of the update, so the update of index 200001 is the first at ``0.1 lr``);
  ``"cosine"``: ``lr * 0.5 * (1 + cos(pi * t))`` with
  ``t = (step - warmup_steps) / (num_steps - warmup_steps)``, reaching 0 at ``num_steps`` (for
  short, fixed budgets, where the whole run is one decay); either after an optional linear
  warm-up from ``0.1 * lr`` over ``warmup_steps``;
* weight decay (added to the gradient before momentum, as PyTorch's SGD): on conv and dense
  kernels; never on biases; on the norm scales that train (the ``scale`` leaves: the heads'
  BatchNorm, ``layers/batch_norm.py``, and GroupNorm) only with ``train.decay_norm_scales``
  (the authors' optimizer groups decay every trained parameter whose name has no ``bias``;
  the backbone's BatchNorm statistics and affine terms are in the ``frozen`` collection and
  never reach the optimizer);
* ``train.bias_lr_factor``: every ``*bias`` leaf learns at this multiple of the scheduled lr
  (the authors' ``DOUBLE_BIAS``: 2), i.e. its update (momentum step, decay included) is
  multiplied by the factor; 1 (the default): no extra transformation;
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
    elif kind == "multistep":
        bounds = [int(b) for b in train_cfg.lr_boundaries]
        if not bounds or any(b < 1 for b in bounds) or bounds != sorted(set(bounds)):
            raise ValueError("train.lr_schedule='multistep' needs train.lr_boundaries: "
                             f"increasing steps >= 1, got {tuple(train_cfg.lr_boundaries)!r}")
        edges = jax.numpy.asarray(bounds, jax.numpy.int32)
        lr, gamma = float(train_cfg.lr), float(train_cfg.lr_gamma)

        def steps(step):
            k = jax.numpy.sum(jax.numpy.asarray(step)[..., None] >= edges, axis=-1)
            return lr * jax.numpy.asarray(gamma, jax.numpy.float32) ** k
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
        raise ValueError("train.lr_schedule: expected 'step', 'multistep' or 'cosine', got "
                         f"{kind!r}")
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


def decay_mask(params, norm_scales: bool = False) -> object:
    """Pytree of bools: True for kernels (weight decay), and for norm ``scale`` leaves when
    ``norm_scales``; False for biases (and else for scales)."""
    decayed = ("kernel", "scale") if norm_scales else ("kernel",)
    return jax.tree_util.tree_map_with_path(
        lambda path, _: _path_names(path)[-1] in decayed, params)


def is_bias(path) -> bool:
    """Whether a parameter path names a bias leaf (its last key ends with ``bias``)."""
    return _path_names(path)[-1].endswith("bias")


def scale_bias_updates(factor: float) -> optax.GradientTransformation:
    """Stateless: every ``*bias`` leaf's update times ``factor`` (the others unchanged)."""
    factor = float(factor)

    def update(updates, state, params=None):
        del params
        return jax.tree_util.tree_map_with_path(
            lambda path, u: u * jax.numpy.asarray(factor, u.dtype) if is_bias(path) else u,
            updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def make_optimizer(params, train_cfg, frozen_stages) -> optax.GradientTransformation:
    parts = []
    if train_cfg.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(train_cfg.grad_clip))
    name = train_cfg.optimizer
    mask = decay_mask(params, bool(train_cfg.decay_norm_scales))
    if name == "sgd":
        parts += [
            optax.add_decayed_weights(train_cfg.weight_decay, mask=mask),
            optax.sgd(learning_rate_schedule(train_cfg), momentum=train_cfg.momentum),
        ]
    elif name == "adamw":
        parts.append(optax.adamw(learning_rate_schedule(train_cfg),
                                 weight_decay=train_cfg.weight_decay, mask=mask))
    else:
        raise ValueError(f"train.optimizer: expected 'sgd' or 'adamw', got {name!r}")
    if float(train_cfg.bias_lr_factor) != 1.0:
        parts.append(scale_bias_updates(train_cfg.bias_lr_factor))
    train_tx = optax.chain(*parts)
    labels = jax.tree_util.tree_map(lambda f: "frozen" if f else "train",
                                    frozen_mask(params, frozen_stages))
    return optax.multi_transform({"train": train_tx, "frozen": optax.set_to_zero()}, labels)
