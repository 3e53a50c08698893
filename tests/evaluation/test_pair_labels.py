"""PairLabels, the relation store of a prediction: lookups, the dense form, the checks, and
memory that does not grow as D^2."""

import numpy as np
import pytest

from mtgrasp_jax.evaluation.pair_labels import PairLabels
from mtgrasp_jax.evaluation.predictions import ImagePrediction
from mtgrasp_jax.labels import CHILD, NONE, PARENT

MIRROR = {PARENT: CHILD, CHILD: PARENT, NONE: NONE}


def test_hand_worked_lookups():
    # 4 detections: (2, 0) CHILD: det 2 is the child of det 0 (it lies on det 0), so (0, 2) is
    # PARENT; (1, 3) PARENT: det 3 lies on det 1; (0, 1) given as none.
    s = PairLabels.from_triples(4, [(2, 0, CHILD), (1, 3, PARENT), (0, 1, NONE)])
    assert s[0, 2] == PARENT and s[2, 0] == CHILD
    assert s[1, 3] == PARENT and s[3, 1] == CHILD
    assert s[0, 1] == NONE and s[1, 0] == NONE and s[2, 3] == NONE
    assert all(s[k, k] == NONE for k in range(4))
    want = np.full((4, 4), NONE)
    want[0, 2], want[2, 0], want[1, 3], want[3, 1] = PARENT, CHILD, PARENT, CHILD
    np.testing.assert_array_equal(np.asarray(s), want)
    i, j, lab = s.pairs()  # stored once per labelled pair, i < j, sorted; the none not kept
    assert (i.tolist(), j.tolist(), lab.tolist()) == ([0, 1], [2, 3], [PARENT, PARENT])
    np.testing.assert_array_equal(s[np.array([0, 2, 3, 1]), np.array([2, 0, 1, 1])],
                                  [PARENT, CHILD, CHILD, NONE])
    assert s.shape == (4, 4)


def test_random_dense_round_trip_and_vector_lookup():
    rng = np.random.default_rng(3)
    for _ in range(50):
        n = int(rng.integers(0, 12))
        up = rng.integers(0, 3, (n, n))
        dense = np.full((n, n), NONE)
        for a in range(n):
            for b in range(a + 1, n):
                dense[a, b], dense[b, a] = up[a, b], MIRROR[int(up[a, b])]
        s = PairLabels.from_dense(dense)
        np.testing.assert_array_equal(np.asarray(s), dense)
        if n:
            ii, jj = rng.integers(0, n, (2, 30))
            np.testing.assert_array_equal(s[ii, jj], dense[ii, jj])
        triples = [(b, a, dense[b, a]) for a in range(n) for b in range(a + 1, n)
                   if rng.random() < 0.7 or dense[a, b] != NONE]
        np.testing.assert_array_equal(np.asarray(PairLabels.from_triples(n, triples)), dense)


def test_checks():
    with pytest.raises(ValueError, match="mirrored"):
        PairLabels.from_dense([[NONE, PARENT], [NONE, NONE]])
    with pytest.raises(ValueError, match="mirrored"):
        PairLabels.from_dense([[PARENT, NONE], [NONE, CHILD]])
    with pytest.raises(ValueError, match=r"relations\[1\]: \(1, 0\) is 'parent' here but "
                                         r"'child' elsewhere"):
        PairLabels.from_triples(2, [(0, 1, PARENT), (1, 0, PARENT)])
    # (1, 0) CHILD says (0, 1) PARENT; an explicit none for (0, 1) contradicts it
    with pytest.raises(ValueError, match=r"relations\[1\]: \(0, 1\) is 'none' here but "
                                         r"'parent' elsewhere"):
        PairLabels.from_triples(2, [(1, 0, CHILD), (0, 1, NONE)])
    with pytest.raises(ValueError, match="out of range"):
        PairLabels.from_triples(2, [(0, 2, PARENT)])
    with pytest.raises(ValueError, match="itself"):
        PairLabels.from_triples(2, [(1, 1, PARENT)])
    with pytest.raises(IndexError):
        PairLabels.from_triples(2, [])[0, 2]


def test_memory_does_not_grow_as_d_squared():
    # 100000 detections (a dense int64 matrix would take 80 GB) with one labelled pair.
    d = 100_000
    boxes = np.tile([0.0, 0.0, 10.0, 10.0], (d, 1))
    p = ImagePrediction.from_pairs(boxes, np.ones(d, np.int64), np.linspace(0, 1, d),
                                   np.zeros((d, 5)), [(99_999, 7, CHILD)])
    assert p.relations.shape == (d, d) and len(p.relations.pairs()[0]) == 1
    assert p.relations[7, 99_999] == PARENT and p.relations[99_999, 7] == CHILD
    assert p.relations[5, 6] == NONE
