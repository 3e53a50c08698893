"""Elementwise loss terms shared by the heads' losses (jit-compatible, float32).

Smooth-L1 and ``beta``: ``smooth_l1(x, beta) = 0.5 x^2 / beta`` for ``|x| < beta`` and
``|x| - 0.5 beta`` otherwise. py-faster-rcnn writes the same function with ``sigma``:
``beta = 1 / sigma^2``; its RPN uses sigma = 3 (``beta = 1/9``), its detection head sigma = 1.

Every head's loss normalises with :func:`safe_div`, ``max(count, 1)``: an empty set gives 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def smooth_l1(x, beta=1.0):
    """Elementwise smooth-L1 (Huber with slope 1); ``beta = 0`` gives L1. See module docstring."""
    ax = jnp.abs(x)
    if beta <= 0:
        return ax
    return jnp.where(ax < beta, 0.5 * x * x / beta, ax - 0.5 * beta)


def softmax_cross_entropy(logits, labels):
    """Softmax cross-entropy per element: logits (..., C), int labels (...) -> (...)."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    lab = jnp.clip(labels.astype(jnp.int32), 0, logits.shape[-1] - 1)
    return -jnp.take_along_axis(logp, lab[..., None], axis=-1)[..., 0]


def sigmoid_cross_entropy(logits, labels):
    """Sigmoid binary cross-entropy per element, stable: softplus(x) - y x."""
    x = logits.astype(jnp.float32)
    return jnp.logaddexp(0.0, x) - labels.astype(jnp.float32) * x


def safe_div(num, count):
    """num / max(count, 1) (count cast to float32)."""
    return num / jnp.maximum(count.astype(jnp.float32), 1.0)
