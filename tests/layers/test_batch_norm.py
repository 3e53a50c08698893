"""The heads' BatchNorms (``layers/batch_norm.py``) against independent references: Flax's own
``nn.BatchNorm`` on the valid rows alone, and NumPy transcriptions of PyTorch's BatchNorm1d
(training: batch mean and biased variance, running statistics moved with the unbiased variance
and momentum 0.1; eval: the running statistics), on random inputs."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.layers.batch_norm import EvalBatchNorm, MaskedBatchNorm, fold_batch_norm

EPS = 1e-5


def _random_variables(rng, c):
    return ({"scale": rng.uniform(0.5, 1.5, c).astype(np.float32),
             "bias": rng.normal(0, 0.3, c).astype(np.float32)},
            {"mean": rng.normal(0, 0.5, c).astype(np.float32),
             "var": rng.uniform(0.5, 2.0, c).astype(np.float32)})


def test_masked_batch_norm_trains_like_batchnorm1d_on_the_valid_rows():
    rng = np.random.default_rng(0)
    b, p, c = 2, 7, 5
    x = rng.normal(1.0, 2.0, (b, p, c)).astype(np.float32)
    valid = rng.uniform(size=(b, p)) < 0.6
    valid[0, 0] = valid[1, 3] = True
    params, stats = _random_variables(rng, c)
    bn = MaskedBatchNorm()
    y, upd = bn.apply({"params": params, "frozen": stats}, jnp.asarray(x), jnp.asarray(valid),
                      True, mutable=["frozen"])

    rows = x[valid].astype(np.float64)                     # PyTorch's batch: the valid pairs
    n = rows.shape[0]
    mu, var = rows.mean(0), rows.var(0)
    ref = (rows - mu) / np.sqrt(var + EPS) * params["scale"] + params["bias"]
    np.testing.assert_allclose(np.asarray(y)[valid], ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(upd["frozen"]["mean"], 0.9 * stats["mean"] + 0.1 * mu, rtol=1e-5)
    np.testing.assert_allclose(upd["frozen"]["var"],
                               0.9 * stats["var"] + 0.1 * var * n / (n - 1), rtol=1e-5)

    # Flax's BatchNorm on the valid rows alone: same outputs and the same input gradient
    ref_bn = nn.BatchNorm(use_running_average=False, momentum=0.9, epsilon=EPS)
    ref_vars = {"params": params, "batch_stats": stats}
    w = rng.normal(size=(b, p, c)).astype(np.float32)

    def ours(xx):
        return jnp.sum(bn.apply({"params": params, "frozen": stats}, xx, jnp.asarray(valid),
                                True) * w * valid[..., None])

    def theirs(rows_):
        out, _ = ref_bn.apply(ref_vars, rows_, mutable=["batch_stats"])
        return jnp.sum(out * w[valid])

    g_ours = np.asarray(jax.grad(ours)(jnp.asarray(x)))
    g_ref = np.asarray(jax.grad(theirs)(jnp.asarray(x[valid])))
    np.testing.assert_allclose(g_ours[valid], g_ref, rtol=1e-4, atol=1e-5)
    assert np.all(g_ours[~valid] == 0)   # padded pairs take no part


def test_masked_batch_norm_eval_uses_running_statistics_and_empty_batches_keep_them():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 4, 6)).astype(np.float32)
    params, stats = _random_variables(rng, 6)
    v = {"params": params, "frozen": stats}
    y = MaskedBatchNorm().apply(v, jnp.asarray(x))
    ref = (x - stats["mean"]) / np.sqrt(stats["var"] + EPS) * params["scale"] + params["bias"]
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)
    _, upd = MaskedBatchNorm().apply(v, jnp.asarray(x), jnp.zeros((3, 4), bool), True,
                                     mutable=["frozen"])
    np.testing.assert_array_equal(upd["frozen"]["mean"], stats["mean"])
    np.testing.assert_array_equal(upd["frozen"]["var"], stats["var"])
    # not mutable (a forward outside the train step): batch statistics, nothing written
    y2 = MaskedBatchNorm().apply(v, jnp.asarray(x), None, True)
    rows = x.reshape(-1, 6).astype(np.float64)
    ref2 = (rows - rows.mean(0)) / np.sqrt(rows.var(0) + EPS) * params["scale"] + params["bias"]
    np.testing.assert_allclose(np.asarray(y2).reshape(-1, 6), ref2, rtol=1e-4, atol=1e-5)


def test_eval_batch_norm_and_its_initial_state():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(2, 3, 3, 4)).astype(np.float32)
    v = EvalBatchNorm().init(jax.random.PRNGKey(0), jnp.asarray(x))
    assert set(v["params"]) == {"scale", "bias"} and set(v["frozen"]) == {"mean", "var"}
    np.testing.assert_array_equal(v["params"]["scale"], np.ones(4))
    np.testing.assert_array_equal(v["frozen"]["var"], np.ones(4))
    params, stats = _random_variables(rng, 4)
    y = EvalBatchNorm().apply({"params": params, "frozen": stats}, jnp.asarray(x))
    ref = (x - stats["mean"]) / np.sqrt(stats["var"] + EPS) * params["scale"] + params["bias"]
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)


def test_fold_batch_norm_into_a_dense_and_a_bias_free_conv():
    rng = np.random.default_rng(3)
    params, stats = _random_variables(rng, 5)
    x = rng.normal(size=(4, 7))
    k, b = rng.normal(size=(7, 5)), rng.normal(size=5)
    ref = ((x @ k + b) - stats["mean"]) / np.sqrt(stats["var"] + EPS) * params["scale"] \
        + params["bias"]
    k2, b2 = fold_batch_norm(k, b, params, stats)
    np.testing.assert_allclose(x @ k2 + b2, ref, rtol=1e-5, atol=1e-5)
    kc = rng.normal(size=(1, 1, 7, 5))
    k3, b3 = fold_batch_norm(kc, None, params, stats)
    ref = ((x @ kc[0, 0]) - stats["mean"]) / np.sqrt(stats["var"] + EPS) * params["scale"] \
        + params["bias"]
    np.testing.assert_allclose(x @ k3[0, 0] + b3, ref, rtol=1e-5, atol=1e-5)
