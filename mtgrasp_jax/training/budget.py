"""Fitting the training schedule to a wall-clock budget (``train.fit_to_budget``).

A fixed ``train.num_steps`` suits one machine: on a faster one the run ends early, on a slower
one ``train.max_minutes`` stops it before the learning rate has decayed. With
``train.fit_to_budget = True`` (and ``train.max_minutes > 0``) a fresh run first trains
``train.fit_calibration_steps`` ordinary steps, times them (and, when the schedule has an online
phase, a few steps of the online variant on a copy of the state, whose result is dropped), and
then sets the schedule so that the whole of it fits the budget:

* ``num_steps`` = N from ``fit_num_steps`` (the remaining time over the mean step time of the
  two phases, with ``train.fit_margin`` of the budget kept free: 10% by default, because on
  the synthetic default the calibration steps ran 4-7% faster than the later steps did on
  average, with the logging, the checkpoints every 250 steps and, online, the NMS loops that
  run longer once the model detects objects);
* every other step count of the schedule is scaled by ``N / num_steps``: the online phase's
  start (``model.relation.online_after_steps``) and, for ``lr_schedule = "step"``,
  ``lr_step`` (for ``"multistep"``, each of ``lr_boundaries``, kept strictly increasing);
  ``warmup_steps`` stays.

The calibration steps keep the learning rates of the nominal schedule (their warm-up does not
depend on ``num_steps``; with a cosine and no warm-up, the first 30 of 4400 steps differ by less
than 0.1%). The fitted values are written into the workdir's ``config.json``, which a resumed
run reads back instead of fitting again; ``train.max_minutes`` stays the hard stop.
"""

from __future__ import annotations

import math


def fit_num_steps(budget_s: float, elapsed_s: float, steps_done: int, offline_step_s: float,
                  online_step_s: float, online_fraction: float, margin: float = 0.05,
                  minimum: int = 1) -> int:
    """The number of steps N whose whole schedule fits in ``budget_s`` seconds.

    With ``a = online_fraction`` (the online phase starts at step ``round(a N)``; ``a >= 1``:
    no online phase), the steps still to run cost
    ``(a N - steps_done) * offline_step_s + (1 - a) N * online_step_s`` seconds, which must fit
    in ``(1 - margin) * budget_s - elapsed_s``:

        N = ((1 - margin) * budget_s - elapsed_s + steps_done * offline_step_s)
            / (a * offline_step_s + (1 - a) * online_step_s)

    rounded down, and at least ``max(minimum, steps_done)``. All times in seconds.
    """
    for name, v in (("budget_s", budget_s), ("offline_step_s", offline_step_s),
                    ("online_step_s", online_step_s)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"fit_num_steps: {name} must be a positive number, got {v}")
    if not 0.0 <= margin < 1.0:
        raise ValueError(f"fit_num_steps: margin must be in [0, 1), got {margin}")
    a = min(max(float(online_fraction), 0.0), 1.0)
    per_step = a * offline_step_s + (1.0 - a) * online_step_s
    left = (1.0 - margin) * budget_s - elapsed_s + steps_done * offline_step_s
    n = math.floor(left / per_step)
    return max(n, int(minimum), int(steps_done))


def scaled_schedule(config, num_steps: int) -> dict:
    """The step counts of ``config``'s schedule for ``num_steps`` steps (see the module
    docstring): ``{"train.num_steps": N, "model.relation.online_after_steps": ..., and
    "train.lr_step" for a step schedule, "train.lr_boundaries" for a multistep one}``."""
    tc = config.train
    old = int(tc.num_steps)
    factor = num_steps / old
    out = {"train.num_steps": int(num_steps)}
    online = int(config.model.relation.online_after_steps)
    out["model.relation.online_after_steps"] = (
        online if online >= old else int(round(online * factor)))
    if tc.lr_schedule == "step":
        out["train.lr_step"] = max(int(round(int(tc.lr_step) * factor)), 1)
    if tc.lr_schedule == "multistep":
        bounds = []
        for b in tc.lr_boundaries:
            bounds.append(max(int(round(int(b) * factor)), bounds[-1] + 1 if bounds else 1))
        out["train.lr_boundaries"] = tuple(bounds)
    return out


def online_fraction(config) -> float:
    """Where the online phase starts, as a share of ``train.num_steps`` (1.0: none)."""
    return min(int(config.model.relation.online_after_steps) / int(config.train.num_steps), 1.0)


def apply_values(config, values: dict) -> None:
    """Set ``{"a.b": value}`` entries on ``config`` in place."""
    for key, value in values.items():
        node = config
        *parents, leaf = key.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = value
