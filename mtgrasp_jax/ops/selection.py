"""Exact top-k selections that do not sort (static shapes, jit- and vmap-compatible).

XLA:CPU lowers ``lax.top_k`` to a full stable sort of the whole axis. For the training step's
small k over the RPN's 10^4 anchors that sort was the largest single cost after the convolutions
(the ATSS-style top-8 anchors per object 40 ms and the anchor sampling's random permutation and
two top-k's 38 ms of a 475 ms synthetic step; ``benchmarks/step_profile.py``). These give the same
results with a few passes over the axis instead:

* ``kth_largest``: the k-th largest value (duplicates counted, as ``lax.top_k(x, k)[0][..., -1]``)
  by k rounds of "take the maximum, remove one occurrence of it"; for small static k;
* ``top_priority_mask``: the k highest-priority eligible elements of a uint32 priority vector
  (ties by lower index), k possibly traced, by a 32-step bisection on the priority's bits and a
  cumulative sum for the ties at the threshold.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def kth_largest(x, k: int):
    """x (..., N) float, k static with 1 <= k <= N -> (...,) the k-th largest value along the
    last axis, counting duplicates (equal to ``lax.top_k(x, k)[0][..., k - 1]``)."""
    n = x.shape[-1]
    if not 1 <= k <= n:
        raise ValueError(f"kth_largest: k must be in [1, {n}], got {k}")
    x = jnp.asarray(x)
    lowest = jnp.asarray(-jnp.inf, x.dtype)
    iota = jnp.arange(n)

    def body(_, carry):
        rest, _ = carry
        top = jnp.max(rest, axis=-1)
        first = jnp.argmax(rest, axis=-1)  # one occurrence of the maximum leaves per round
        return jnp.where(iota == first[..., None], lowest, rest), top

    _, value = jax.lax.fori_loop(0, k, body, (x, jnp.full(x.shape[:-1], lowest, x.dtype)))
    return value


def top_priority_mask(priority, eligible, k):
    """Mask of the k eligible elements of highest priority.

    Args:
      priority: (N,) uint32 (e.g. ``jax.random.bits``); equal priorities rank by lower index.
      eligible: (N,) bool.
      k: int, static or traced, >= 0.
    Returns:
      (N,) bool with ``min(k, eligible.sum())`` True entries, all eligible: every eligible
      element whose priority is above the k-th highest eligible priority, and of those equal to
      it the lowest-indexed ones that fill up to k.
    """
    priority = jnp.asarray(priority, jnp.uint32)
    eligible = jnp.asarray(eligible, bool)
    k = jnp.asarray(k, jnp.int32)

    def count_at_least(t):
        return jnp.sum((eligible & (priority >= t)).astype(jnp.int32))

    def body(i, t):
        bit = jnp.left_shift(jnp.uint32(1), (31 - i).astype(jnp.uint32))
        trial = t | bit
        return jnp.where(count_at_least(trial) >= k, trial, t)

    # The largest t with at least k eligible priorities >= t: the k-th highest one (or 0 when
    # fewer than k are eligible, which then selects them all).
    t = jax.lax.fori_loop(0, 32, body, jnp.uint32(0))
    above = eligible & (priority > t)
    ties = eligible & (priority == t)
    room = k - jnp.sum(above.astype(jnp.int32))
    tie_rank = jnp.cumsum(ties.astype(jnp.int32)) - 1
    return above | (ties & (tie_rank < room))


def gather_rows(x, idx):
    """x: (B, N, ...) and idx: (B, ...) int -> x[b, idx[b, ...]] for every image b."""
    return jax.vmap(lambda a, i: a[i])(x, idx)
