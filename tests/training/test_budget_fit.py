"""train.fit_to_budget: the step-count arithmetic against a brute-force search, the scaled
schedule, and a real (tiny) run that fits, records and resumes its schedule."""

import json

import numpy as np
import pytest

from mtgrasp_jax.training import loop
from mtgrasp_jax.training.budget import fit_num_steps, online_fraction, scaled_schedule


def test_fit_num_steps_hand_worked():
    # 950 s usable, 100 s used, 30 steps done at 0.2 s: 856 s over 0.25 s per step = 3424.
    n = fit_num_steps(1000.0, 100.0, 30, 0.2, 0.3, 0.5, margin=0.05)
    assert n == 3424
    # Check: 3424 steps cost (1712 - 30) * 0.2 + 1712 * 0.3 = 850.0 s, 3425 cost 850.25 s.
    assert (0.5 * 3424 - 30) * 0.2 + 0.5 * 3424 * 0.3 <= 850.0 + 1e-9
    assert (0.5 * 3425 - 30) * 0.2 + 0.5 * 3425 * 0.3 > 850.0


def test_fit_num_steps_is_the_largest_fitting_count_on_random_inputs():
    rng = np.random.default_rng(0)
    for _ in range(200):
        budget = rng.uniform(20, 2000)
        off = rng.uniform(0.01, 1.0)
        on = off * rng.uniform(1.0, 2.0)
        frac = rng.choice([rng.uniform(0.2, 0.9), 1.0])
        done = int(rng.integers(2, 40))
        elapsed = rng.uniform(0, 0.3) * budget
        margin = rng.uniform(0, 0.1)
        n = fit_num_steps(budget, elapsed, done, off, on, frac, margin)
        usable = (1 - margin) * budget - elapsed
        # Continuous phase split (a N need not be an integer): brute force over N.
        ks = np.arange(done, 200000)
        fits = ks[(frac * ks - done) * off + (1 - frac) * ks * on <= usable + 1e-9]
        best = int(fits.max()) if fits.size else done
        if best < 200000 - 1:
            assert n == best, (n, best)


def test_fit_num_steps_floors_and_rejects_bad_input():
    assert fit_num_steps(10.0, 50.0, 30, 0.2, 0.3, 0.5, minimum=101) == 101   # over budget
    assert fit_num_steps(10.0, 50.0, 300, 0.2, 0.3, 0.5, minimum=101) == 300  # never below done
    with pytest.raises(ValueError, match="offline_step_s"):
        fit_num_steps(10.0, 0.0, 0, 0.0, 0.3, 0.5)
    with pytest.raises(ValueError, match="margin"):
        fit_num_steps(10.0, 0.0, 0, 0.1, 0.3, 0.5, margin=1.0)


def test_scaled_schedule(tiny):
    tiny.train.num_steps = 4400
    tiny.model.relation.online_after_steps = 2400
    tiny.train.lr_schedule = "cosine"
    assert scaled_schedule(tiny, 6600) == {"train.num_steps": 6600,
                                           "model.relation.online_after_steps": 3600}
    assert online_fraction(tiny) == pytest.approx(2400 / 4400)
    tiny.train.lr_schedule = "step"
    tiny.train.lr_step = 1000
    tiny.model.relation.online_after_steps = 10**9     # no online phase: left as it is
    assert scaled_schedule(tiny, 2200) == {"train.num_steps": 2200,
                                           "model.relation.online_after_steps": 10**9,
                                           "train.lr_step": 500}
    assert online_fraction(tiny) == 1.0


class _StepClock:
    """A fake loop clock: each offline train step takes 1.0 s, each online one 1.5 s, and
    nothing else (compiles, data) takes time, so the fitted schedule is known exactly."""

    def __init__(self, monkeypatch):
        self.t = 0.0
        real = loop.make_train_step
        monkeypatch.setattr(loop, "_now", lambda: self.t)

        def make(config, model, tx, mesh, online_relations=False):
            fn = real(config, model, tx, mesh, online_relations=online_relations)

            def timed(state, batch):
                out = fn(state, batch)
                self.t += 1.5 if online_relations else 1.0
                return out
            return timed
        monkeypatch.setattr(loop, "make_train_step", make)


def test_a_run_fits_records_and_resumes_its_schedule(tiny, tmp_path, capsys, monkeypatch):
    _StepClock(monkeypatch)
    tiny.train.num_steps = 400
    tiny.train.lr_step = 200
    tiny.train.checkpoint_every = 1000
    tiny.model.relation.online_after_steps = 200     # half the nominal schedule is online
    tiny.train.max_minutes = 1.0
    tiny.train.fit_to_budget = True
    tiny.train.fit_calibration_steps = 3
    tiny.train.fit_margin = 0.05
    workdir = tmp_path / "w"
    loop.train(tiny, workdir)
    # Hand-worked: step 1 compiles (1 s), steps 2-4 are timed (1 s each), then the online step
    # compiles (1.5 s) and 3 online steps are timed on copies (1.5 s each): 10 s used, 2.5 s of
    # compiles to come, 57 s usable. N = floor((57 - 10 - 2.5 + 4 * 1.0) / (0.5 * 1.0 + 0.5 *
    # 1.5)) = floor(48.5 / 1.25) = 38, online from 19, lr_step 19.
    rec = json.loads((workdir / "schedule_fit.json").read_text())
    assert rec["values"] == {"train.num_steps": 38, "model.relation.online_after_steps": 19,
                             "train.lr_step": 19}
    assert rec["fitted_at_step"] == 4 and rec["nominal_num_steps"] == 400
    assert (rec["offline_step_s"], rec["online_step_s"]) == (1.0, 1.5)
    assert (rec["elapsed_s"], rec["recompile_s"]) == (10.0, 2.5)
    saved = json.loads((workdir / "config.json").read_text())
    assert saved["train"]["num_steps"] == 38 == tiny.train.num_steps
    assert saved["model"]["relation"]["online_after_steps"] == 19
    err = capsys.readouterr().err
    assert "fit_to_budget: 38 steps (nominal 400)" in err
    # The whole fitted schedule ran (10 s + 15 offline + 19 online steps = 53.5 s < 60 s).
    assert "stopping at step" not in err and "done: step 38" in err
    lines = (workdir / "metrics.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["step"] == 38
    # Resume: a fresh nominal config gets the fitted schedule back without fitting again.
    fresh = tiny.copy_and_resolve_references()
    fresh.train.num_steps = 400
    fresh.model.relation.online_after_steps = 200
    loop.train(fresh, workdir)
    err = capsys.readouterr().err
    assert "resuming the fitted schedule" in err and "fit_to_budget: 38" not in err
    assert fresh.train.num_steps == 38 and fresh.model.relation.online_after_steps == 19


def test_fit_needs_a_budget(tiny, tmp_path):
    tiny.train.fit_to_budget = True
    tiny.train.max_minutes = 0.0
    with pytest.raises(ValueError, match="max_minutes > 0"):
        loop.train(tiny, tmp_path / "w")
