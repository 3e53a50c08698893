"""Relationship tree and planning on hand-made relation matrices (labels: PARENT=0: the column
object lies on the row object; CHILD=1; NONE=2)."""

import numpy as np
import pytest

from mtgrasp_jax.labels import CHILD, NONE, PARENT
from mtgrasp_jax.runtime.planning import grasp_order, next_object, resolve_target
from mtgrasp_jax.runtime.relation_tree import build_relation_tree, combine_directions

NAMES = ("__background__", "box", "book", "cup", "apple", "pen")


def probs(n, on, conf=0.9):
    """(n, n, 3) consistent probabilities: ``on`` = {(top, bottom): confidence or None}."""
    p = np.zeros((n, n, 3))
    p[..., NONE] = 0.9
    p[..., PARENT] = p[..., CHILD] = 0.05
    for (top, bottom), c in on.items():
        c = conf if c is None else c
        r = (1 - c) / 2
        p[bottom, top] = [c, r, r]          # bottom is the parent of top
        p[top, bottom] = [r, c, r]          # top is the child of bottom
    return p


def tree(n, on, scores=None, classes=None, **kw):
    scores = np.linspace(0.9, 0.6, n) if scores is None else np.asarray(scores)
    classes = np.arange(1, n + 1) if classes is None else np.asarray(classes)
    return build_relation_tree(probs(n, on), scores, classes, NAMES, **kw)


def edges(t):
    return {(e.child, e.parent) for e in t.edges}  # (top, bottom)


def check_topological(t, order):
    """Independent check: everything lying on an object is grasped before it."""
    pos = {o: k for k, o in enumerate(order)}
    for e in t.edges:
        if e.parent in pos:
            assert e.child in pos and pos[e.child] < pos[e.parent], (e, order)


def test_chain():
    t = tree(3, {(0, 1): None, (1, 2): None})     # 0 on 1 on 2
    assert edges(t) == {(0, 1), (1, 2)}
    assert t.leaves == [0] and t.roots == [2] and not t.dropped
    assert t.children[2] == [1] and t.parents[0] == [1] and t.above(2) == {0, 1}
    step = next_object(t, "book")                  # class 2 = object 1
    assert step.index == 0 and "covered" in step.reason
    assert next_object(t, target_index=0).index == 0
    assert "free" in next_object(t, target_index=0).reason
    assert grasp_order(t) == [0, 1, 2]
    assert grasp_order(t, target_index=1) == [0, 1]
    text = t.render()
    assert "0 box" in text and "table" in text and "[leaf]" in text


def test_several_roots_order_by_score():
    # stacks: 1 on 0; 3 on 2; 4 alone. Scores make 3 the best leaf, then 4, then 1.
    scores = [0.5, 0.7, 0.6, 0.95, 0.8]
    t = tree(5, {(1, 0): None, (3, 2): None}, scores=scores)
    assert t.roots == [0, 2, 4] and t.leaves == [1, 3, 4]
    order = grasp_order(t)
    assert sorted(order) == list(range(5))
    check_topological(t, order)
    assert order == [3, 4, 1, 2, 0]                # greedy: best free object each time
    assert next_object(t).index == 3


def test_target_at_bottom_of_stack_of_four():
    # 3 on 2 on 1 on 0, plus an unrelated 4; the target is object 0 (class "box").
    t = tree(5, {(3, 2): None, (2, 1): None, (1, 0): None})
    step = next_object(t, "box")
    assert step.index == 3
    for k in (1, 2, 3):
        assert f"{k} " in step.reason
    order = grasp_order(t, "box")
    assert order == [3, 2, 1, 0]                   # 4 is never touched
    check_topological(t, order)
    # the same with the class id and with the detection index
    assert grasp_order(t, 1) == grasp_order(t, target_index=0) == order


def test_branching_stack_choice_is_highest_score():
    # 1 and 2 both lie on 0; 3 lies on 2. Walking up from 0: 2 (score 0.8) beats 1 (0.7).
    t = tree(4, {(1, 0): None, (2, 0): None, (3, 2): None}, scores=[0.9, 0.7, 0.8, 0.6])
    assert next_object(t, target_index=0).index == 3
    order = grasp_order(t, target_index=0)
    assert order[-1] == 0 and sorted(order) == [0, 1, 2, 3]
    check_topological(t, order)


def test_missing_target():
    t = tree(3, {(0, 1): None}, scores=[0.6, 0.9, 0.8])  # classes 1, 2, 3
    assert resolve_target(t, "apple") is None
    step = next_object(t, "apple")                 # class 4 is not detected
    assert step.index == 2                         # highest-scoring leaf (0.8 > 0.6; 1 is covered)
    assert "not detected" in step.reason
    assert next_object(t, 4).index == 2
    order = grasp_order(t, "apple")                # everything, in a valid order
    assert sorted(order) == [0, 1, 2]
    check_topological(t, order)
    with pytest.raises(ValueError, match="unknown class"):
        next_object(t, "giraffe")


def test_class_target_picks_highest_scoring_instance():
    t = tree(3, {(2, 0): None}, scores=[0.9, 0.6, 0.5], classes=[3, 3, 1])
    assert resolve_target(t, "cup") == 0
    assert next_object(t, "cup").index == 2       # the best cup is covered by object 2


def test_cycle_broken_at_least_confident_edge():
    # 0 on 1 (0.9), 1 on 2 (0.8), 2 on 0 (0.6): a cycle; the 0.6 edge must go.
    t = tree(3, {(0, 1): 0.9, (1, 2): 0.8, (2, 0): 0.6})
    assert edges(t) == {(0, 1), (1, 2)}
    assert len(t.dropped) == 1
    d = t.dropped[0]
    assert (d.child, d.parent, d.reason) == (2, 0, "cycle")
    assert d.confidence == pytest.approx(0.6)
    assert "dropped" in t.render()
    check_topological(t, grasp_order(t))


def test_parent_and_child_at_once():
    # direction (0, 1) says "1 lies on 0" (0.9); direction (1, 0) says "0 lies on 1" (0.7).
    p = probs(2, {})
    p[0, 1] = [0.9, 0.05, 0.05]
    p[1, 0] = [0.7, 0.2, 0.1]
    for combine in ("average", "directional"):
        t = build_relation_tree(p, combine=combine)
        assert edges(t) == {(1, 0)}, combine
        assert [(d.child, d.parent, d.reason) for d in t.dropped] == [(0, 1, "parent_and_child")]
        assert t.dropped[0].confidence == pytest.approx(0.7)
    t = build_relation_tree(p)                     # averaged confidence of the kept edge
    assert t.edges[0].confidence == pytest.approx((0.9 + 0.2) / 2)


def test_combine_directions_is_mirror_symmetric():
    rng = np.random.default_rng(1)
    p = rng.dirichlet(np.ones(3), size=(5, 5))
    q = combine_directions(p)
    np.testing.assert_allclose(q[..., PARENT], np.swapaxes(q[..., CHILD], 0, 1))
    np.testing.assert_allclose(q[..., NONE], np.swapaxes(q[..., NONE], 0, 1))
    np.testing.assert_allclose(q[0, 1, PARENT], (p[0, 1, PARENT] + p[1, 0, CHILD]) / 2)


@pytest.mark.parametrize("combine", ["average", "directional"])
def test_random_predictions_give_a_consistent_tree(combine):
    rng = np.random.default_rng(2)
    for _ in range(20):
        n = int(rng.integers(1, 9))
        p = rng.dirichlet(np.ones(3) * 0.5, size=(n, n))
        t = build_relation_tree(p, rng.uniform(size=n), combine=combine)
        # acyclic: Kahn's algorithm removes every node
        indeg = [len(t.children[i]) for i in range(n)]
        free = [i for i in range(n) if indeg[i] == 0]
        seen = 0
        while free:
            c = free.pop()
            seen += 1
            for par in t.parents[c]:
                indeg[par] -= 1
                if indeg[par] == 0:
                    free.append(par)
        assert seen == n
        assert not any((e.child, e.parent) in {(f.parent, f.child) for f in t.edges}
                       for e in t.edges)
        order = grasp_order(t)
        assert sorted(order) == list(range(n))
        check_topological(t, order)
        for tgt in range(n):
            o = grasp_order(t, target_index=tgt)
            assert o[-1] == tgt and t.above(tgt) <= set(o)
            check_topological(t, o)


def test_empty_and_errors():
    t = build_relation_tree(np.zeros((0, 0, 3)))
    assert t.num_objects == 0 and t.leaves == [] and grasp_order(t) == []
    with pytest.raises(ValueError, match="no objects"):
        next_object(t)
    t = tree(2, {})
    with pytest.raises(ValueError, match="not both"):
        next_object(t, "box", target_index=0)
    with pytest.raises(ValueError, match="out of range"):
        next_object(t, target_index=5)


def test_equal_scores_and_no_scores_break_ties_by_lowest_index():
    """The documented "ties: lowest index" rule, for every choice planning makes; without
    scores (zeros) the whole order comes from it."""
    # no relations, no scores: clearing the table goes 0, 1, 2, 3
    t = build_relation_tree(probs(4, {}), None, np.arange(1, 5), NAMES)
    assert next_object(t).index == 0
    assert grasp_order(t) == [0, 1, 2, 3]
    # 1 on 0 and 3 on 2, equal scores: the free objects are 1 and 3 -> 1; then 0 is free -> 0
    for scores in (None, [0.7] * 4):
        t = build_relation_tree(probs(4, {(1, 0): None, (3, 2): None}), scores,
                                np.arange(1, 5), NAMES)
        assert grasp_order(t) == [1, 0, 3, 2]
    # walking up from a covered target: 1 and 2 both lie on 0 with equal scores -> 1
    t = build_relation_tree(probs(3, {(1, 0): None, (2, 0): None}), [0.5, 0.8, 0.8],
                            np.arange(1, 4), NAMES)
    assert next_object(t, target_index=0).index == 1
    assert grasp_order(t, target_index=0) == [1, 2, 0]
    # two detections of the target class with equal scores: the lower index is the target
    t = build_relation_tree(probs(3, {(0, 2): None}), [0.6, 0.9, 0.6], [3, 1, 3], NAMES)
    assert resolve_target(t, "cup") == 0
    assert next_object(t, "cup").index == 0 and "free" in next_object(t, "cup").reason
    # a missing target: the best free object among equals is the lowest index
    t = build_relation_tree(probs(3, {(0, 1): None}), [0.5, 0.5, 0.5], [1, 2, 3], NAMES)
    assert next_object(t, "apple").index == 0
