"""ops.selection against sorts written out in NumPy, on random inputs with ties."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.ops import selection


@pytest.mark.parametrize("shape,k", [((7,), 1), ((3, 50), 8), ((2, 4, 300), 5), ((5, 9), 9)])
def test_kth_largest_matches_a_sort(shape, k):
    rng = np.random.default_rng(k + len(shape))
    for trial in range(4):
        x = rng.uniform(-1, 1, shape).astype(np.float32)
        if trial % 2:  # many ties: the k-th value counts duplicates
            x = np.round(x * 3) / 3
        want = -np.sort(-x, axis=-1)[..., k - 1]
        got = np.asarray(jax.jit(selection.kth_largest, static_argnums=1)(x, k))
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got, np.asarray(jax.lax.top_k(x, k)[0][..., -1]))


def test_kth_largest_rejects_k_out_of_range():
    with pytest.raises(ValueError, match=r"k must be in \[1, 4\], got 5"):
        selection.kth_largest(jnp.zeros((2, 4)), 5)


def _reference_mask(priority, eligible, k):
    """Eligible elements ordered by (priority descending, index ascending); the first k."""
    idx = np.flatnonzero(eligible)
    order = idx[np.lexsort((idx, -priority[idx].astype(np.int64)))]
    out = np.zeros(len(priority), bool)
    out[order[:k]] = True
    return out


@pytest.mark.parametrize("n", [1, 17, 400])
def test_top_priority_mask_matches_a_sort(n):
    rng = np.random.default_rng(n)
    fn = jax.jit(selection.top_priority_mask)
    for trial in range(12):
        hi = [2 ** 32, 4, 2 ** 31, 1][trial % 4]  # 4 and 1: ties nearly everywhere
        priority = rng.integers(0, hi, n, dtype=np.uint64).astype(np.uint32)
        if trial % 3 == 0:
            priority[: n // 2] = np.uint32(2 ** 32 - 1)  # the largest value, tied
        eligible = rng.uniform(size=n) < rng.uniform(0, 1)
        k = int(rng.integers(0, n + 3))
        got = np.asarray(fn(priority, eligible, k))
        np.testing.assert_array_equal(got, _reference_mask(priority, eligible, k))
        assert got.sum() == min(k, eligible.sum())


def test_top_priority_mask_with_a_traced_k_under_vmap():
    rng = np.random.default_rng(5)
    priority = rng.integers(0, 2 ** 32, (3, 60), dtype=np.uint64).astype(np.uint32)
    eligible = rng.uniform(size=(3, 60)) < 0.5
    ks = np.array([0, 7, 100])
    got = np.asarray(jax.jit(jax.vmap(selection.top_priority_mask))(priority, eligible, ks))
    for b in range(3):
        np.testing.assert_array_equal(got[b], _reference_mask(priority[b], eligible[b], ks[b]))
