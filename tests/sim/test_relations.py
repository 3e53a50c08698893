"""Support relations read from the settled contacts of hand-built stacks."""

import numpy as np
from stacks import instance, settled_world

from mtgrasp_jax.labels import CHILD, NONE, PARENT
from mtgrasp_jax.sim.relations import has_cycle, relation_matrix, support_pairs


def test_box_on_box():
    w = settled_world([instance("box"), instance("box")], [(0, 0, 0.026), (0.01, 0, 0.08)])
    assert support_pairs(w) == {(0, 1)}
    rel = relation_matrix(support_pairs(w), [0, 1])
    assert rel[0, 1] == PARENT and rel[1, 0] == CHILD and rel[0, 0] == NONE


def test_bar_across_two_blocks_has_two_fathers():
    w = settled_world([instance("cube"), instance("cube"), instance("bar")],
                      [(-0.06, 0, 0.023), (0.06, 0, 0.023), (0, 0, 0.065)])
    assert w.positions()[2, 2] > 0.05          # the bar rests on the blocks, not the table
    assert support_pairs(w) == {(0, 2), (1, 2)}


def test_three_in_a_tower_gives_direct_contacts_only():
    w = settled_world([instance("box"), instance("box"), instance("cube")],
                      [(0, 0, 0.026), (0, 0, 0.078), (0, 0, 0.128)])
    pairs = support_pairs(w)
    assert pairs == {(0, 1), (1, 2)}           # not (0, 2): the cube does not touch the bottom
    assert not has_cycle(pairs)


def test_side_by_side_touching_is_not_support():
    a = instance("box")
    hx = a.parts[0].size[0]
    w = settled_world([a, instance("box")], [(-hx, 0, 0.026), (hx + 0.0005, 0, 0.026)])
    assert np.linalg.norm(w.positions()[0] - w.positions()[1]) < 2 * hx + 0.01  # touching
    assert support_pairs(w) == set()


def test_cycles_are_found():
    assert has_cycle({(0, 1), (1, 0)})
    assert has_cycle({(0, 1), (1, 2), (2, 0)})
    assert not has_cycle({(0, 1), (0, 2), (1, 2)})


# The same stacks listed upper object first: MuJoCo's contact normal then points down (from the
# upper geom to the lower one), so the rule must read |normal z| and the sign for the order.

def test_box_on_box_listed_upper_first():
    w = settled_world([instance("box"), instance("box")], [(0.01, 0, 0.08), (0, 0, 0.026)])
    assert w.positions()[0, 2] > w.positions()[1, 2] + 0.03
    assert support_pairs(w) == {(1, 0)}
    rel = relation_matrix(support_pairs(w), [0, 1])
    assert rel[1, 0] == PARENT and rel[0, 1] == CHILD


def test_tower_listed_top_first():
    w = settled_world([instance("cube"), instance("box"), instance("box")],
                      [(0, 0, 0.128), (0, 0, 0.078), (0, 0, 0.026)])
    assert support_pairs(w) == {(2, 1), (1, 0)}


def test_bar_across_two_blocks_listed_bar_first():
    w = settled_world([instance("bar"), instance("cube"), instance("cube")],
                      [(0, 0, 0.065), (-0.06, 0, 0.023), (0.06, 0, 0.023)])
    assert w.positions()[0, 2] > 0.05
    assert support_pairs(w) == {(1, 0), (2, 0)}
