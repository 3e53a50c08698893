"""The seeded scene generator: deterministic per seed, and the scene types' constraints."""

import numpy as np
import pytest

from mtgrasp_jax.sim.relations import support_pairs
from mtgrasp_jax.sim.scenes import NUM_OBJECTS, generate_scene

pytestmark = pytest.mark.gl  # every test here renders (tests/sim/conftest.py)


def test_same_seed_same_scene_other_seed_other_scene():
    a = generate_scene("familiar", 5, 1)
    b = generate_scene("familiar", 5, 1)
    assert [o.cls for o in a.objects] == [o.cls for o in b.objects]
    assert np.array_equal(a.poses, b.poses) and a.target == b.target
    c = generate_scene("familiar", 6, 1)
    assert c.poses.shape != a.poses.shape or not np.allclose(c.poses, a.poses)


def test_scene_types():
    clutter = generate_scene("cluttered", 0, 0)
    lo, hi = NUM_OBJECTS["cluttered"]
    assert lo <= len(clutter.objects) <= hi
    assert support_pairs(clutter.build()) == set()
    stack = generate_scene("familiar", 0, 0)
    assert 2 <= len(stack.objects) <= 5
    w = stack.build()
    assert support_pairs(w)                          # something lies on something
    assert np.all(w.positions()[:, 2] > 0)           # all on the table
