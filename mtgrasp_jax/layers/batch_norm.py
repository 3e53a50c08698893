"""The heads' BatchNorm layers, as the authors' heads have them (``configs/vmrd.py``).

Two kinds, both with PyTorch's eps 1e-5 and channels on the last axis:

* :class:`EvalBatchNorm` (``model.grasp.trunk_norm = "eval_bn"``): the authors' grasp trunk,
  a BatchNorm2d kept in eval mode while it trains: ``(x - mean) / sqrt(var + eps) * scale +
  bias`` with trainable ``scale`` / ``bias`` (collection ``params``) and statistics that never
  change (collection ``frozen``; 0 / 1 from the start, an imported checkpoint's values).
* :class:`MaskedBatchNorm` (``model.relation.mlp_norm = "batch_norm"``): the authors' relation
  MLP, a BatchNorm1d that trains normally. In training it normalises with the mean and the
  biased variance of the VALID rows of its input only (the padded pairs of the fixed-shape batch
  are no samples) and, when the ``frozen`` collection is mutable (the train step), moves its
  running statistics towards them: ``running = (1 - momentum) running + momentum batch``, with
  the unbiased variance, as PyTorch (momentum 0.1). At inference it uses the running
  statistics. Under data parallelism the statistics are the global batch's (the jitted step
  sees global arrays).

``fold_batch_norm`` turns an inference-mode BatchNorm into the layer before it (the ONNX
graphs use it).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.layers.resnet import BN_EPS  # PyTorch's BatchNorm default, the authors' everywhere

MOMENTUM = 0.1       # PyTorch's: running = (1 - m) running + m batch


def _statistics(module: nn.Module, c: int):
    mean = module.variable("frozen", "mean", lambda: jnp.zeros((c,), jnp.float32))
    var = module.variable("frozen", "var", lambda: jnp.ones((c,), jnp.float32))
    return mean, var


def _affine(module: nn.Module, c: int):
    scale = module.param("scale", nn.initializers.ones, (c,), jnp.float32)
    bias = module.param("bias", nn.initializers.zeros, (c,), jnp.float32)
    return scale, bias


class EvalBatchNorm(nn.Module):
    """Inference-mode BatchNorm with a trainable affine: x (..., C) -> (..., C).

    Variables: params ``scale`` (init 1; PyTorch >= 1.0's default, 0.4's drew U(0, 1)),
    ``bias`` (0); frozen ``mean`` (0), ``var`` (1), never updated."""

    eps: float = BN_EPS

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        mean, var = _statistics(self, c)
        scale, bias = _affine(self, c)
        s = scale * jax.lax.rsqrt(var.value + self.eps)
        return x * s.astype(x.dtype) + (bias - mean.value * s).astype(x.dtype)


class MaskedBatchNorm(nn.Module):
    """BatchNorm1d over the valid rows: x (..., C), valid (...) bool -> (..., C).

    train=False: the running statistics (frozen ``mean``, ``var``). train=True: the valid rows'
    mean and biased variance (over every leading axis), and the running statistics updated when
    the ``frozen`` collection is mutable and the batch has a valid row. Rows that are not valid
    are normalised with the same statistics (their outputs are ignored downstream).
    """

    eps: float = BN_EPS
    momentum: float = MOMENTUM

    @nn.compact
    def __call__(self, x, valid=None, train: bool = False):
        c = x.shape[-1]
        mean, var = _statistics(self, c)
        scale, bias = _affine(self, c)
        x = x.astype(jnp.float32)
        if not train:
            mu, v = mean.value, var.value
        else:
            w = (jnp.ones(x.shape[:-1], jnp.float32) if valid is None
                 else valid.astype(jnp.float32))
            w = w.reshape(-1, 1)
            rows = x.reshape(-1, c)
            n = jnp.sum(w)
            mu = jnp.sum(w * rows, axis=0) / jnp.maximum(n, 1.0)
            v = jnp.sum(w * jnp.square(rows - mu), axis=0) / jnp.maximum(n, 1.0)
            if self.is_mutable_collection("frozen") and not self.is_initializing():
                unbiased = jax.lax.stop_gradient(v * n / jnp.maximum(n - 1.0, 1.0))
                m = jnp.where(n > 0, self.momentum, 0.0)
                mean.value = (1.0 - m) * mean.value + m * jax.lax.stop_gradient(mu)
                var.value = (1.0 - m) * var.value + m * unbiased
        return (x - mu) * jax.lax.rsqrt(v + self.eps) * scale + bias


def fold_batch_norm(kernel, bias, bn_params: dict, bn_stats: dict, eps: float = BN_EPS
                    ) -> tuple[np.ndarray, np.ndarray]:
    """A layer (kernel with output channels on its LAST axis: Dense (in, out) or Conv HWIO;
    bias (out,) or None for a bias-free conv) followed by an inference-mode BatchNorm
    (``bn_params`` scale / bias, ``bn_stats`` mean / var) -> one layer's (kernel, bias), float32:
    ``W s``, ``(b - mean) s + bias_bn`` with ``s = scale / sqrt(var + eps)``."""
    s = (np.asarray(bn_params["scale"], np.float64)
         / np.sqrt(np.asarray(bn_stats["var"], np.float64) + eps))
    k = np.asarray(kernel, np.float64) * s
    b = np.zeros(s.shape) if bias is None else np.asarray(bias, np.float64)
    b = (b - np.asarray(bn_stats["mean"], np.float64)) * s + np.asarray(bn_params["bias"])
    return k.astype(np.float32), b.astype(np.float32)
