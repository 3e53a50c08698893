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


GROUP_RANK_BITS = 8   # the high bits of a balanced positive's priority: 255 - its group rank


def group_balanced_priority(priority, eligible, group):
    """Priorities that take the eligible elements group by group in turns.

    Each eligible element's rank among the eligible elements of its group (by ``priority``,
    highest first; equal priorities by lower index) goes into the top ``GROUP_RANK_BITS`` bits
    as ``255 - min(rank, 255)`` and the element's own priority fills the low bits: the
    highest priorities are then every group's best element (in random order), then every
    group's second, and so on. So the k best hold ``floor(k / G)`` or ``ceil(k / G)`` of each
    of G groups that have that many, and a group with fewer gives its share to the others.

    priority (N,) uint32, eligible (N,) bool, group (N,) int -> (N,) uint32. O(N^2).
    """
    priority = jnp.asarray(priority, jnp.uint32)
    eligible = jnp.asarray(eligible, bool)
    group = jnp.asarray(group)
    n = priority.shape[0]
    idx = jnp.arange(n)
    before = (priority[None, :] > priority[:, None]) | (
        (priority[None, :] == priority[:, None]) & (idx[None, :] < idx[:, None]))
    same = (group[None, :] == group[:, None]) & eligible[None, :]
    rank = jnp.sum((same & before).astype(jnp.int32), axis=1)
    top = (255 - jnp.minimum(rank, 255)).astype(jnp.uint32)
    low = jnp.right_shift(priority, jnp.uint32(GROUP_RANK_BITS))
    return jnp.left_shift(top, jnp.uint32(32 - GROUP_RANK_BITS)) | low


def sample_mask(key, positive, negative, num_samples: int, positive_fraction: float,
                positive_group=None):
    """The sample as masks over the N elements.

    Args:
      key: PRNG key (one image).
      positive, negative: (N,) bool eligibility masks. An element in both counts as positive.
      num_samples: static total number of slots S.
      positive_fraction: static; at most ``cap = int(S * positive_fraction)`` positives.
      positive_group: optional (N,) int: the positives are then taken group by group in turns
        (``group_balanced_priority``; e.g. the GT object each RoI matched, so that a thin
        object with few good proposals gets as many RoIs as a large one), not uniformly.
    Returns:
      pos_selected, neg_selected: (N,) bool. ``pos_selected.sum() == min(#positive, cap)``;
      ``neg_selected.sum() == min(#negative, num_samples - pos_selected.sum())``; selections are
      subsets of the eligible masks.
    """
    positive = jnp.asarray(positive, bool)
    negative = jnp.asarray(negative, bool) & ~positive
    priority = jax.random.bits(key, positive.shape, jnp.uint32)
    pos_priority = priority
    if positive_group is not None:
        pos_priority = group_balanced_priority(priority, positive, positive_group)
    pos_sel = top_priority_mask(pos_priority, positive,
                                num_positive_cap(num_samples, positive_fraction))
    n_pos = jnp.sum(pos_sel.astype(jnp.int32))
    neg_sel = top_priority_mask(priority, negative, num_samples - n_pos)
    return pos_sel, neg_sel


def sample_indices(key, positive, negative, num_samples: int, positive_fraction: float,
                   positive_group=None):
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
    pos_sel, neg_sel = sample_mask(key, positive, negative, num_samples, positive_fraction,
                                   positive_group)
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
