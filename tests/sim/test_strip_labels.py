"""The tree panel of the benchmark's strip (``viz.draw_relation_graph``, 240 x 320 there): no
label covers another label or a node (issue 40: ``0:disc`` was drawn under ``1:cylinder``)."""

import itertools

import numpy as np
import pytest

from mtgrasp_jax import viz
from mtgrasp_jax.labels import CHILD, NONE, PARENT, SIM_CLASSES, VMRD_CLASSES

SIZE = (240, 320)            # the strip's panel: the simulator's image size


def _stack(n, pairs):
    rel = np.full((n, n), NONE)
    for lo, up in pairs:     # up lies on lo
        rel[lo, up], rel[up, lo] = PARENT, CHILD
    return rel


def _meet(a, b) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def _check(rel, classes, names=SIM_CLASSES, size=SIZE, scores=None):
    lay = viz.relation_graph_layout(rel, classes, names, size, scores)
    assert not lay.overlaps
    h, w = size
    r = lay.radius
    nodes = [(x - r, y - r, x + r, y + r) for x, y in lay.centres]
    for i, b in enumerate(lay.label_boxes):
        assert 0 <= b[0] and b[2] < w and 0 <= b[1] and b[3] < h - viz.GRAPH_FOOTER, (i, b)
        assert not any(_meet(b, nd) for nd in nodes), (lay.texts[i], b)
    for i, j in itertools.combinations(range(len(classes)), 2):
        assert not _meet(lay.label_boxes[i], lay.label_boxes[j]), (lay.texts[i], lay.texts[j])
        assert np.hypot(*(lay.centres[i] - lay.centres[j])) >= 2 * r      # nodes apart
    # the picture writes each label inside its box: dark ink there
    img = viz.draw_relation_graph(rel, classes, names, size, scores)
    for b in lay.label_boxes:
        assert img[b[1]:b[3] + 1, b[0]:b[2] + 1].min() < 60
    return lay


def test_the_issue_case_a_disc_under_a_cylinder_with_neighbours():
    # 0:disc under 1:cylinder, beside four objects in the top row (the strip of issue 40)
    rel = _stack(6, [(0, 1)])
    _check(rel, [6, 5, 3, 3, 7, 2], scores=np.array([0.87, 0.93, 0.94, 0.93, 0.86, 1.0]))


def test_nine_objects_in_one_row():
    _check(_stack(9, []), [5, 6, 5, 7, 7, 6, 1, 2, 3])
    _check(_stack(9, []), [5, 7, 5, 7, 7, 5, 7, 5, 7], scores=np.full(9, 0.99))


def test_a_tower_of_nine():
    _check(_stack(9, [(i, i + 1) for i in range(8)]), [5, 6, 5, 7, 7, 6, 1, 2, 3])


@pytest.mark.parametrize("seed", range(4))
def test_random_stacks_of_two_to_nine(seed):
    rng = np.random.default_rng(seed)
    for _ in range(25):
        n = int(rng.integers(2, 10))
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if rng.uniform() < 0.3]
        perm = rng.permutation(n)
        pairs = [(int(perm[i]), int(perm[j])) for i, j in pairs]
        scores = rng.uniform(0.5, 1.0, n) if rng.uniform() < 0.5 else None
        _check(_stack(n, pairs), rng.integers(1, len(SIM_CLASSES), n), scores=scores)


def test_long_vmrd_names_in_the_evaluation_panel():
    # evaluate.py's picture: a tree panel of (H, max(240, 0.8 H)) beside a VMRD image
    _check(_stack(6, [(0, 1), (2, 3)]), [13, 22, 8, 13, 22, 8], VMRD_CLASSES, (480, 384),
           scores=np.ones(6))
