"""Fixed-count random sampling of positives and negatives (static shapes, jit-compatible).

Faster R-CNN samples at most ``num_samples * positive_fraction`` positives uniformly at random
and fills the rest of ``num_samples`` with random negatives (as many as there are). Here the
randomness is one uniform random permutation of the N elements per call: every eligible element
gets the priority ``permutation[i]`` (distinct integers, so no ties), and ``lax.top_k`` over the
priorities of the eligible elements picks the sample. The chosen subsets are uniformly random
among all subsets of the right size.

Everything is for ONE image and one PRNG key; batch with ``jax.vmap`` over keys and masks, e.g.
``jax.vmap(sample_mask, in_axes=(0, 0, 0, None, None))(jax.random.split(key, B), pos, neg,
256, 0.5)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def num_positive_cap(num_samples: int, positive_fraction: float) -> int:
    """Static maximum number of positives, ``int(num_samples * positive_fraction)``."""
    return int(num_samples * positive_fraction)


def _top_eligible(priority, eligible, k):
    """Indices (k,) of the k highest-priority eligible elements (descending) and their validity."""
    n = priority.shape[0]
    score = jnp.where(eligible, priority, -1)
    kk = min(k, n)
    if kk == 0:
        return jnp.zeros((k,), jnp.int32), jnp.zeros((k,), bool)
    val, idx = jax.lax.top_k(score, kk)
    ok = val >= 0
    if kk < k:  # fewer elements than requested slots: pad with invalid entries
        idx = jnp.concatenate([idx, jnp.zeros((k - kk,), idx.dtype)])
        ok = jnp.concatenate([ok, jnp.zeros((k - kk,), bool)])
    return idx.astype(jnp.int32), ok


def sample_indices(key, positive, negative, num_samples: int, positive_fraction: float):
    """Sample a fixed-size list of element indices, positives first.

    Args:
      key: PRNG key (one image).
      positive, negative: (N,) bool eligibility masks. An element in both counts as positive.
      num_samples: static total number of slots S.
      positive_fraction: static; at most ``int(S * positive_fraction)`` positives are taken.
    Returns:
      indices: (S,) int32 into the N elements; slots ``[0, n_pos)`` hold the sampled positives,
        slots ``[n_pos, n_pos + n_neg)`` the sampled negatives, the rest are padding (index 0);
      is_positive: (S,) bool, True on the positive slots;
      valid: (S,) bool, True on the positive and negative slots.
      Here ``n_pos = min(#positive, cap)`` and ``n_neg = min(#negative, S - n_pos)``.
    """
    positive = jnp.asarray(positive, bool)
    negative = jnp.asarray(negative, bool) & ~positive
    n = positive.shape[0]
    cap = num_positive_cap(num_samples, positive_fraction)
    priority = jax.random.permutation(key, n).astype(jnp.int32)

    pos_idx, pos_ok = _top_eligible(priority, positive, cap)
    neg_idx, neg_ok = _top_eligible(priority, negative, num_samples)
    n_pos = jnp.sum(pos_ok.astype(jnp.int32))

    slot = jnp.arange(num_samples, dtype=jnp.int32)
    is_pos = slot < n_pos
    neg_slot = jnp.clip(slot - n_pos, 0, num_samples - 1)
    pos_slot = jnp.clip(slot, 0, max(cap - 1, 0))
    if cap > 0:
        from_pos = pos_idx[pos_slot]
    else:
        from_pos = jnp.zeros((num_samples,), jnp.int32)
    indices = jnp.where(is_pos, from_pos, neg_idx[neg_slot])
    valid = is_pos | neg_ok[neg_slot]
    indices = jnp.where(valid, indices, 0)
    return indices, is_pos, valid


def sample_mask(key, positive, negative, num_samples: int, positive_fraction: float):
    """Like :func:`sample_indices` but as masks over the N elements.

    Args: as :func:`sample_indices`; positive, negative: (N,) bool.
    Returns:
      pos_selected, neg_selected: (N,) bool. ``pos_selected.sum() == min(#positive, cap)`` with
      ``cap = int(num_samples * positive_fraction)``; ``neg_selected.sum() == min(#negative,
      num_samples - pos_selected.sum())``; selections are subsets of the eligible masks.
    """
    n = jnp.asarray(positive).shape[0]
    idx, is_pos, valid = sample_indices(key, positive, negative, num_samples, positive_fraction)
    pos_sel = jnp.zeros((n,), bool).at[jnp.where(valid & is_pos, idx, n)].set(True, mode="drop")
    neg_sel = jnp.zeros((n,), bool).at[jnp.where(valid & ~is_pos, idx, n)].set(True, mode="drop")
    return pos_sel, neg_sel
