import jax
import numpy as np
import pytest

from mtgrasp_jax.ops import sampling


def _random_masks(rng, n, p_pos, p_neg):
    u = rng.uniform(size=n)
    pos = u < p_pos
    neg = (u >= p_pos) & (u < p_pos + p_neg)
    return pos, neg


@pytest.mark.parametrize("n,num,frac,p_pos,p_neg", [
    (200, 32, 0.5, 0.05, 0.5),   # few positives
    (200, 32, 0.25, 0.5, 0.4),   # positives capped
    (50, 64, 0.5, 0.3, 0.3),     # fewer negatives than slots
    (10, 256, 0.5, 0.2, 0.3),    # more slots than elements
    (100, 16, 0.0, 0.3, 0.3),    # no positives allowed
    (100, 16, 1.0, 0.0, 0.0),    # nothing eligible
])
def test_exact_counts_and_eligibility(n, num, frac, p_pos, p_neg):
    rng = np.random.default_rng(n + num)
    both = jax.jit(lambda k, p, q: (sampling.sample_mask(k, p, q, num, frac),
                                    sampling.sample_indices(k, p, q, num, frac)))
    cap = int(num * frac)
    for trial in range(5):
        pos, neg = _random_masks(rng, n, p_pos, p_neg)
        key = jax.random.key(trial)
        (ps, ns), (idx, is_pos, valid) = jax.tree.map(np.asarray, both(key, pos, neg))
        n_pos = min(pos.sum(), cap)
        assert ps.sum() == n_pos
        assert ns.sum() == min(neg.sum(), num - n_pos)
        assert not (ps & ~pos).any() and not (ns & ~neg).any()

        assert idx.shape == (num,) and idx.dtype == np.int32
        n_valid = n_pos + min(neg.sum(), num - n_pos)
        np.testing.assert_array_equal(is_pos, np.arange(num) < n_pos)  # positives first
        np.testing.assert_array_equal(valid, np.arange(num) < n_valid)  # then negatives
        chosen = idx[valid]
        assert len(np.unique(chosen)) == len(chosen)
        assert pos[idx[is_pos]].all() and neg[idx[valid & ~is_pos]].all()
        # the two forms agree for the same key
        np.testing.assert_array_equal(np.flatnonzero(ps), np.sort(idx[is_pos]))
        np.testing.assert_array_equal(np.flatnonzero(ns), np.sort(idx[valid & ~is_pos]))


def test_overlapping_masks_count_as_positive():
    pos = np.array([True, True, False, False])
    neg = np.array([True, False, True, True])
    ps, ns = jax.jit(sampling.sample_mask, static_argnums=(3, 4))(jax.random.key(0), pos, neg,
                                                                   4, 0.5)
    np.testing.assert_array_equal(ps, pos)
    np.testing.assert_array_equal(ns, [False, False, True, True])


def test_different_keys_give_different_samples():
    rng = np.random.default_rng(1)
    pos, neg = _random_masks(rng, 500, 0.2, 0.6)
    fn = jax.jit(lambda k: sampling.sample_indices(k, pos, neg, 64, 0.25)[0])
    a, b, c = (np.asarray(fn(jax.random.key(i))) for i in (0, 1, 0))
    assert not np.array_equal(np.sort(a[:16]), np.sort(b[:16]))
    assert not np.array_equal(np.sort(a[16:]), np.sort(b[16:]))
    np.testing.assert_array_equal(a, c)


def test_uniform_selection_frequency():
    n, trials = 30, 2000
    pos = np.zeros(n, bool)
    pos[:10] = True
    neg = np.zeros(n, bool)
    neg[12:] = True  # 18 negatives
    keys = jax.random.split(jax.random.key(42), trials)
    ps, ns = jax.jit(jax.vmap(
        lambda k: sampling.sample_mask(k, pos, neg, 8, 0.25)))(keys)  # 2 pos, 6 neg
    fp = np.asarray(ps).sum(0)
    fn = np.asarray(ns).sum(0)
    assert fp[~pos].sum() == 0 and fn[~neg].sum() == 0
    # expected 2000 * 2/10 = 400 per positive and 2000 * 6/18 = 667 per negative
    np.testing.assert_allclose(fp[pos], 400, rtol=0.2)
    np.testing.assert_allclose(fn[neg], trials * 6 / 18, rtol=0.2)


def test_vmap_over_images():
    rng = np.random.default_rng(3)
    pos = rng.uniform(size=(3, 100)) < 0.1
    neg = rng.uniform(size=(3, 100)) > 0.5
    neg &= ~pos
    keys = jax.random.split(jax.random.key(0), 3)
    fn = jax.jit(jax.vmap(lambda k, p, n: sampling.sample_mask(k, p, n, 20, 0.5)))
    ps, ns = map(np.asarray, fn(keys, pos, neg))
    assert ps.shape == (3, 100)
    for b in range(3):
        assert ps[b].sum() == min(pos[b].sum(), 10)
        assert ns[b].sum() == min(neg[b].sum(), 20 - int(ps[b].sum()))
