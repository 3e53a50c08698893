"""The parallel-jaw gripper lifts a box from a good grasp and fails on one that misses it."""

from types import SimpleNamespace

import numpy as np
from stacks import instance, settled_world

from mtgrasp_jax.sim.gripper import execute_grasp


def _world():
    return settled_world([instance("box"), instance("cube")], [(0, 0, 0.026), (0, 0.15, 0.023)])


def _grasp(position, width):
    return SimpleNamespace(position=np.asarray(position, float), approach=np.array([0, 0, -1.0]),
                           closing=np.array([0.0, 1.0, 0.0]), width=width)


def test_lifts_a_box_from_a_good_grasp():
    w = _world()
    box = w.objects[0].parts[0].size                 # half extents (m)
    top = w.positions()[0] + [0, 0, box[2]]
    out = execute_grasp(w, _grasp(top, 2 * box[1] + 0.02))
    assert out.held == 0
    assert out.moved == [] and out.fell == []
    assert not w.on_table[0] and w.on_table[1]       # put away; the cube stays
    assert w.positions()[1, 1] > 0.14


def test_fails_on_a_grasp_that_misses():
    w = _world()
    before = w.positions()[0].copy()
    box = w.objects[0].parts[0].size
    out = execute_grasp(w, _grasp(before + [0.09, 0, box[2]], 2 * box[1] + 0.02))
    assert out.held is None
    assert w.on_table[0] and np.linalg.norm(w.positions()[0] - before) < 0.01


def test_too_narrow_an_opening_lifts_nothing():
    w = _world()
    box = w.objects[0].parts[0].size
    top = w.positions()[0] + [0, 0, box[2]]
    out = execute_grasp(w, _grasp(top, 2 * box[1] - 0.03))   # the fingers land on the top
    assert out.held is None and out.contact_stop > 0
