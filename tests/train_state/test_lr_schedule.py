"""train.lr_schedule: the step and cosine schedules against a direct transcription of their
formulas (module docstring of train_state/optimizer.py) on random settings, and bad settings."""

import math

import ml_collections
import numpy as np
import pytest

from mtgrasp_jax.train_state.optimizer import learning_rate_schedule


def _train_cfg(**kw):
    c = ml_collections.ConfigDict(dict(lr=0.02, lr_schedule="step", lr_step=100, lr_gamma=0.1,
                                       warmup_steps=0, num_steps=1000))
    c.update(kw)
    return c


def _reference(c, step):
    if step < c.warmup_steps:
        return 0.1 * c.lr + (c.lr - 0.1 * c.lr) * step / c.warmup_steps
    if c.lr_schedule == "step":
        return c.lr * c.lr_gamma ** (step // c.lr_step)
    t = (step - c.warmup_steps) / (c.num_steps - c.warmup_steps)
    return c.lr * 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0)))


@pytest.mark.parametrize("kind", ["step", "cosine"])
def test_schedule_matches_formula_on_random_settings(kind):
    rng = np.random.default_rng(7)
    for _ in range(6):
        num = int(rng.integers(200, 5000))
        c = _train_cfg(lr_schedule=kind, lr=float(rng.uniform(1e-3, 0.1)),
                       lr_step=int(rng.integers(50, num)), lr_gamma=float(rng.uniform(0.05, 0.5)),
                       warmup_steps=int(rng.integers(0, 150)), num_steps=num)
        f = learning_rate_schedule(c)
        for step in list(rng.integers(0, num + 50, 40)) + [0, c.warmup_steps, num]:
            np.testing.assert_allclose(float(f(int(step))), _reference(c, int(step)),
                                       rtol=1e-5, atol=1e-9, err_msg=f"{kind} step {step} {c}")


def test_cosine_ends_at_zero_and_is_monotone_after_warmup():
    c = _train_cfg(lr_schedule="cosine", warmup_steps=100, num_steps=5400)
    f = learning_rate_schedule(c)
    values = np.array([float(f(s)) for s in range(100, 5401, 50)])
    assert values[0] == pytest.approx(0.02)
    assert np.all(np.diff(values) <= 1e-9)
    assert float(f(5400)) == pytest.approx(0.0, abs=1e-9)
    # 80% of the way through the decay the lr is below 10% of its peak (the config's comment)
    assert float(f(100 + int(0.8 * 5300))) < 0.1 * 0.02


def test_bad_schedule_settings_are_named():
    with pytest.raises(ValueError, match="lr_schedule: expected 'step', 'multistep' or "
                       "'cosine', got 'linear'"):
        learning_rate_schedule(_train_cfg(lr_schedule="linear"))
    with pytest.raises(ValueError, match="num_steps .100. > warmup_steps .100."):
        learning_rate_schedule(_train_cfg(lr_schedule="cosine", num_steps=100, warmup_steps=100))
