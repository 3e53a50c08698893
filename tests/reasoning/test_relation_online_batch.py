"""The relation MLP's BatchNorm in the online phase (``relation.mlp_norm = "batch_norm"``,
``configs/vmrd.py``): the ground-truth pairs and the detections' pairs go through the head as one
batch, as in the authors' code, so the running statistics move once per step, with momentum 0.1,
towards the statistics of the valid pairs of both sets (a NumPy transcription of PyTorch's
BatchNorm1d update)."""

import flax.linen as nn
import jax
import numpy as np
import pytest
from tiny_setup import tiny_paper_config

from mtgrasp_jax.data.sources import load_records
from mtgrasp_jax.layers.batch_norm import MOMENTUM, MaskedBatchNorm
from mtgrasp_jax.model.network import MultiTaskNet, build_model
from mtgrasp_jax.training.loop import make_train_iterator
from mtgrasp_jax.training.step import init_state


@pytest.fixture(scope="module")
def online_forward(tiny_root):
    """One online train forward of the tiny paper config, with every MaskedBatchNorm call's
    (x, valid, train) recorded, from running statistics set far from any batch's."""
    cfg = tiny_paper_config(tiny_root)
    cfg.model.relation.score_threshold = 0.0   # random weights: every detection takes part
    model = build_model(cfg)
    state, _ = init_state(cfg, model)
    batch = next(make_train_iterator(cfg, load_records(cfg, "trainval")))
    rel_stats = jax.device_get(state.frozen["relation_head"])
    start = {name: {"mean": np.full_like(s["mean"], 50.0), "var": np.full_like(s["var"], 40.0)}
             for name, s in rel_stats.items()}
    frozen = dict(jax.device_get(state.frozen), relation_head=start)
    calls = []   # (name, x, valid, train), recorded while tracing

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, MaskedBatchNorm) and context.method_name == "__call__":
            x, valid, train = (list(args) + [None, False])[:3]
            calls.append((context.module.name, x, valid, train))
        return next_fun(*args, **kwargs)

    def forward(p, f, b, k):
        with nn.intercept_methods(record):
            out, updated = model.apply({"params": p, "frozen": f}, b, k, True,
                                       method=MultiTaskNet.train_outputs, mutable=["frozen"])
        return out, updated, [(x, v) for _, x, v, _ in calls]

    out, updated, arrays = jax.device_get(
        jax.jit(forward)(state.params, frozen, batch, jax.random.PRNGKey(3)))
    calls = [(name, np.asarray(x), np.asarray(v), train)
             for (name, _, _, train), (x, v) in zip(calls, arrays, strict=True)]
    return cfg, start, calls, out, updated["frozen"]


def test_online_phase_runs_the_relation_batch_norm_once_on_both_pair_sets(online_forward):
    cfg, _, calls, out, _ = online_forward
    names = [c[0] for c in calls]
    assert sorted(names) == [f"bn{i}" for i in range(len(cfg.model.relation.hidden))], names
    _, x, valid, train = calls[0]
    assert train
    b, p = out.relation.pair_valid.shape
    # one batch: image i's ground-truth pairs at row 2i, its detections' pairs at row 2i + 1
    assert x.shape[:2] == valid.shape == (2 * b, p)
    np.testing.assert_array_equal(valid[0::2], out.relation.pair_valid)
    # the online pairs' mask is the detections' pair mask and their labels' validity
    assert not np.any(out.relation.online_pair_valid & ~valid[1::2])
    assert valid[0::2].any() and valid[1::2].any()


def test_running_statistics_move_once_towards_both_sets_valid_pairs(online_forward):
    cfg, start, calls, _, frozen = online_forward
    for name, x, valid, _ in calls:
        rows = x.reshape(-1, x.shape[-1]).astype(np.float64)[valid.reshape(-1)]
        n = rows.shape[0]
        mu = rows.mean(axis=0)
        var = rows.var(axis=0) * n / (n - 1)          # PyTorch keeps the unbiased variance
        want_mean = (1 - MOMENTUM) * start[name]["mean"] + MOMENTUM * mu
        want_var = (1 - MOMENTUM) * start[name]["var"] + MOMENTUM * var
        got = frozen["relation_head"][name]
        np.testing.assert_allclose(got["mean"], want_mean, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(got["var"], want_var, rtol=1e-4, atol=1e-4)
