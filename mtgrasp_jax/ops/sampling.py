"""Fixed-count random sampling of positives and negatives (static shapes, jit-compatible).

Faster R-CNN samples at most ``num_samples * positive_fraction`` positives uniformly at random
and fills the rest of ``num_samples`` with random negatives (as many as there are). Here the
randomness is one vector of uniform random 32-bit priorities per call (``jax.random.bits``):
the sample is the highest-priority eligible elements (``ops.selection.top_priority_mask``; equal
priorities, rare, rank by index), so the chosen subsets are uniformly random among all subsets
of the right size. No sort is involved (a permutation and ``lax.top_k`` over the RPN's 10^4
anchors were sorts, 38 ms of the synthetic train step on XLA:CPU; see ``ops/selection.py``).
Within the positive and the negative slots the sampled elements are in index order.

Everything is for ONE image and one PRNG key; batch with ``jax.vmap`` over keys and masks, e.g.
``jax.vmap(sample_mask, in_axes=(0, 0, 0, None, None))(jax.random.split(key, B), pos, neg,
256, 0.5)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mtgrasp_jax.ops.selection import top_priority_mask


def num_positive_cap(num_samples: int, positive_fraction: float) -> int:
    """Static maximum number of positives, ``int(num_samples * positive_fraction)``."""
    return int(num_samples * positive_fraction)


def sample_mask(key, positive, negative, num_samples: int, positive_fraction: float):
    """The sample as masks over the N elements.

    Args:
      key: PRNG key (one image).
      positive, negative: (N,) bool eligibility masks. An element in both counts as positive.
      num_samples: static total number of slots S.
      positive_fraction: static; at most ``cap = int(S * positive_fraction)`` positives.
    Returns:
      pos_selected, neg_selected: (N,) bool. ``pos_selected.sum() == min(#positive, cap)``;
      ``neg_selected.sum() == min(#negative, num_samples - pos_selected.sum())``; selections are
      subsets of the eligible masks.
    """
    positive = jnp.asarray(positive, bool)
    negative = jnp.asarray(negative, bool) & ~positive
    priority = jax.random.bits(key, positive.shape, jnp.uint32)
    pos_sel = top_priority_mask(priority, positive,
                                num_positive_cap(num_samples, positive_fraction))
    n_pos = jnp.sum(pos_sel.astype(jnp.int32))
    neg_sel = top_priority_mask(priority, negative, num_samples - n_pos)
    return pos_sel, neg_sel


def sample_indices(key, positive, negative, num_samples: int, positive_fraction: float):
    """The same sample (``sample_mask``, same key) as a fixed-size list of indices.

    Args: as :func:`sample_mask`.
    Returns:
      indices: (S,) int32 into the N elements; slots ``[0, n_pos)`` hold the sampled positives,
        slots ``[n_pos, n_pos + n_neg)`` the sampled negatives (each group in index order), the
        rest are padding (index 0);
      is_positive: (S,) bool, True on the positive slots;
      valid: (S,) bool, True on the positive and negative slots.
      Here ``n_pos = min(#positive, cap)`` and ``n_neg = min(#negative, S - n_pos)``.
    """
    pos_sel, neg_sel = sample_mask(key, positive, negative, num_samples, positive_fraction)
    n = pos_sel.shape[0]
    n_pos = jnp.sum(pos_sel.astype(jnp.int32))
    n_neg = jnp.sum(neg_sel.astype(jnp.int32))
    slot = jnp.where(pos_sel, jnp.cumsum(pos_sel.astype(jnp.int32)) - 1,
                     jnp.where(neg_sel, n_pos + jnp.cumsum(neg_sel.astype(jnp.int32)) - 1,
                               num_samples))
    indices = jnp.zeros((num_samples,), jnp.int32).at[slot].set(
        jnp.arange(n, dtype=jnp.int32), mode="drop")
    s = jnp.arange(num_samples, dtype=jnp.int32)
    return indices, s < n_pos, s < n_pos + n_neg
