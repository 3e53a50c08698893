"""Whole episodes on a simple stack: ground-truth perception takes the cube off the bar first;
without reasoning it pulls the bar from under the cube."""

import pytest
from stacks import cube_on_bar_scene

from mtgrasp_jax.sim.episode import run_episode
from mtgrasp_jax.sim.perception import GroundTruthPerception, NoReasoning

pytestmark = pytest.mark.gl  # every test here renders (tests/sim/conftest.py)


def test_ground_truth_episode_succeeds_in_the_right_order():
    scene, _ = cube_on_bar_scene(target=0)             # target: the bar under the cube
    r = run_episode(scene, GroundTruthPerception(), max_steps=4)
    assert r.success and r.cause == "success"
    assert [s.held_class for s in r.steps] == ["cube", "bar"]
    assert not any(s.wrong_order for s in r.steps)
    assert set(r.steps[0].times) == {"render", "inference", "runtime", "physics"}


def test_without_reasoning_the_bar_is_pulled_from_under_the_cube():
    scene, _ = cube_on_bar_scene(target=0)
    r = run_episode(scene, NoReasoning(GroundTruthPerception()), max_steps=4)
    assert not r.success and r.cause == "wrong order"
    assert r.steps[0].held_class == "bar" and r.steps[0].wrong_order
