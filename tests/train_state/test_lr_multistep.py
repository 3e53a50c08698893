"""train.lr_schedule = "multistep" (train_state/optimizer.py) against the authors' loop
(trainval_net.py at a2f7b43: after each update ``iter_counter += 1``, and the lr is multiplied
by gamma when ``iter_counter % (lr_decay_step + 1) == 0``) and a direct formula on random
boundaries; its checks (config_check) and its fit to a budget (training/budget.py)."""

import ml_collections
import numpy as np
import pytest

from configs import get_config
from mtgrasp_jax.train_state.optimizer import learning_rate_schedule
from mtgrasp_jax.training.budget import scaled_schedule
from mtgrasp_jax.training.config_check import config_problem


def _cfg(**kw):
    c = ml_collections.ConfigDict(dict(lr=1e-3, lr_schedule="multistep", lr_boundaries=(5, 9),
                                       lr_gamma=0.1, lr_step=100, warmup_steps=0,
                                       num_steps=20))
    c.update(kw)
    return c


def their_lrs(lr, gamma, decay_step, n):
    """The lr each of their first ``n`` updates uses (0-based update index)."""
    out = np.empty(n)
    iter_counter = 0
    for k in range(n):
        out[k] = lr                      # optimizer.step() with the current lr
        iter_counter += 1
        if iter_counter % (decay_step + 1) == 0:
            lr *= gamma
    return out


def test_the_authors_schedule_update_by_update():
    c = get_config("vmrd_authors").train
    assert c.lr_schedule == "multistep" and tuple(c.lr_boundaries) == (200001, 400002)
    n = int(c.num_steps)
    want = their_lrs(c.lr, c.lr_gamma, 200000, n)
    got = np.asarray(learning_rate_schedule(c)(np.arange(n)), np.float64)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # the updates either side of each step
    assert got[200000] == pytest.approx(1e-3) and got[200001] == pytest.approx(1e-4)
    assert got[400001] == pytest.approx(1e-4) and got[400002] == pytest.approx(1e-5)
    # configs/vmrd.py keeps the paper's text: every 20000 steps
    v = get_config("vmrd").train
    assert (v.lr_schedule, v.lr_step) == ("step", 20000)


def test_multistep_matches_the_formula_on_random_boundaries():
    rng = np.random.default_rng(4)
    for _ in range(8):
        num = int(rng.integers(50, 3000))
        bounds = tuple(sorted({int(b) for b in rng.integers(1, num, int(rng.integers(1, 5)))}))
        c = _cfg(lr=float(rng.uniform(1e-4, 0.1)), lr_gamma=float(rng.uniform(0.05, 0.9)),
                 lr_boundaries=bounds, warmup_steps=int(rng.integers(0, 20)), num_steps=num)
        steps = np.concatenate([rng.integers(0, num + 10, 60), np.array(bounds),
                                np.array(bounds) - 1, [0]])
        got = np.asarray(learning_rate_schedule(c)(steps), np.float64)
        for s, g in zip(steps, got, strict=True):
            if s < c.warmup_steps:
                want = 0.1 * c.lr + 0.9 * c.lr * s / c.warmup_steps
            else:
                want = c.lr * c.lr_gamma ** sum(int(s) >= b for b in bounds)
            assert g == pytest.approx(want, rel=1e-5), (s, bounds)


def test_bad_boundaries_are_refused():
    for bounds in [(), (5, 5), (9, 5), (0, 4)]:
        with pytest.raises(ValueError, match="needs train.lr_boundaries"):
            learning_rate_schedule(_cfg(lr_boundaries=bounds))
    c = get_config("vmrd_authors")
    assert config_problem(c) is None
    for bounds, msg in [((), "needs one or more strictly increasing"),
                        ((10, 10), "needs one or more strictly increasing"),
                        ((0, 10), "needs one or more strictly increasing"),
                        ((1.5,), "must be a tuple of integers")]:
        c.train.lr_boundaries = bounds
        assert config_problem(c) == f"config.train.lr_boundaries = {bounds!r}: " + (
            "the multistep schedule " if "needs" in msg else "") + msg + (
            " steps >= 1" if "needs" in msg else ""), bounds
    c.train.lr_schedule = "step"
    c.train.lr_boundaries = ()
    assert config_problem(c) is None        # unused by the other schedules


def test_the_other_new_fields_are_checked():
    c = get_config("vmrd")
    c.train.bias_lr_factor = 0.0
    assert config_problem(c) == ("config.train.bias_lr_factor = 0.0: must be a finite number "
                                 "> 0")
    c.train.bias_lr_factor = 2.0
    c.data.relation_labels = "both"
    assert config_problem(c) == ("config.data.relation_labels = 'both': expected one of "
                                 "'mirrored', 'one_sided'")


def test_fit_to_budget_scales_the_boundaries():
    c = get_config("vmrd_authors")
    out = scaled_schedule(c, 50798)
    assert out["train.lr_boundaries"] == (20001, 40002)
    tiny = scaled_schedule(c, 3)            # never two at one step, never below 1
    assert tiny["train.lr_boundaries"] == (1, 2)
    assert "train.lr_boundaries" not in scaled_schedule(get_config("vmrd"), 100)
