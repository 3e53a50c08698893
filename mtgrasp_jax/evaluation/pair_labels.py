"""The relation labels of one image's detections, stored per labelled pair.

``PairLabels`` holds the labels (``labels`` ids: PARENT, CHILD, NONE) of the ordered pairs of
D detections in memory proportional to the number of pairs that were labelled PARENT or CHILD,
not to D^2: a prediction file with thousands of detections in one image needs no dense D x D
matrix. Each unordered pair {i, j}, i < j, is kept once, as the label of (i, j); the label of
(j, i) is its mirror, the diagonal and every pair never labelled are NONE.

* ``store[i, j]``: the label of the ordered pair (i, j); ``i`` and ``j`` may be integer arrays
  of one shape (a vectorised lookup, an int64 array back);
* ``np.asarray(store)``: the dense (D, D) matrix, mirrored, NONE diagonal (for small D);
* ``store.pairs()``: ``(i, j, label)`` arrays of the labelled pairs, i < j, by (i, j).

Built from a dense matrix (:meth:`PairLabels.from_dense`, which checks that it is mirrored
with a NONE diagonal) or from ``(i, j, rel)`` triples (:meth:`PairLabels.from_triples`, which
checks the indices and that the two directions of a pair agree). Problems raise ``ValueError``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from mtgrasp_jax.labels import CHILD, MIRROR_INDEX, NONE, PARENT, RELATION_NAMES

_MIRROR = np.asarray(MIRROR_INDEX, np.int64)


class PairLabels:
    """Relation labels of ``num`` detections, one entry per labelled unordered pair."""

    __slots__ = ("num", "_keys", "_labels")

    def __init__(self, num: int, i=(), j=(), labels=()):
        """``i < j`` index arrays of the labelled pairs and the label of each (i, j)."""
        self.num = int(num)
        i = np.asarray(i, np.int64).reshape(-1)
        j = np.asarray(j, np.int64).reshape(-1)
        labels = np.asarray(labels, np.int64).reshape(-1)
        if not (len(i) == len(j) == len(labels)):
            raise ValueError("PairLabels: i, j and labels differ in length")
        if np.any((i < 0) | (i >= j) | (j >= self.num)):
            raise ValueError(f"PairLabels: pairs must satisfy 0 <= i < j < {self.num}")
        if np.any((labels != PARENT) & (labels != CHILD)):
            raise ValueError("PairLabels: stored labels must be PARENT or CHILD")
        keys = i * max(self.num, 1) + j
        order = np.argsort(keys, kind="stable")
        keys, labels = keys[order], labels[order]
        if np.any(keys[1:] == keys[:-1]):
            raise ValueError("PairLabels: a pair is given twice")
        self._keys, self._labels = keys, labels

    # -- construction -----------------------------------------------------------------------------

    @classmethod
    def from_dense(cls, matrix) -> PairLabels:
        """From a (D, D) label matrix; it must be mirrored with a NONE diagonal."""
        rel = np.asarray(matrix, np.int64)
        if rel.ndim != 2 or rel.shape[0] != rel.shape[1]:
            raise ValueError(f"relations shape {rel.shape}, want a square matrix")
        if np.any((rel < 0) | (rel > 2)):
            raise ValueError("relation ids must be PARENT, CHILD or NONE")
        if not np.array_equal(rel, _MIRROR[rel.T]) or np.any(np.diag(rel) != NONE):
            raise ValueError("relations must be mirrored with a NONE diagonal")
        i, j = np.nonzero(np.triu(rel != NONE, 1))
        return cls(rel.shape[0], i, j, rel[i, j])

    @classmethod
    def from_triples(cls, num: int, triples: Iterable[tuple[int, int, int]]) -> PairLabels:
        """From ``(i, j, rel)`` triples, ``rel`` the label of the ordered pair (i, j).

        A pair given in neither direction is NONE. Raises ``ValueError`` (naming the triple as
        ``relations[k]``) for an index out of range, ``i == j``, an unknown label, or two
        labels of one unordered pair that do not mirror each other.
        """
        given: dict[tuple[int, int], int] = {}  # (lo, hi) -> label of (lo, hi), NONE included
        for k, (i, j, r) in enumerate(triples):
            i, j, r = int(i), int(j), int(r)
            if not (0 <= i < num and 0 <= j < num):
                raise ValueError(f"relations[{k}]: index out of range for {num} detections")
            if i == j:
                raise ValueError(f"relations[{k}]: a detection cannot be related to itself ({i})")
            if r not in (PARENT, CHILD, NONE):
                raise ValueError(f"relations[{k}]: unknown relation id {r}")
            lo, hi, up = (i, j, r) if i < j else (j, i, int(_MIRROR[r]))
            prev = given.setdefault((lo, hi), up)
            if prev != up:
                mine = prev if i < j else int(_MIRROR[prev])  # the earlier label, as (i, j)
                raise ValueError(
                    f"relations[{k}]: ({i}, {j}) is {RELATION_NAMES[r]!r} here but "
                    f"{RELATION_NAMES[mine]!r} elsewhere (the two directions must mirror)")
        kept = [(lo, hi, r) for (lo, hi), r in given.items() if r != NONE]
        arr = np.asarray(kept, np.int64).reshape(-1, 3)
        return cls(num, arr[:, 0], arr[:, 1], arr[:, 2])

    # -- reading ----------------------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        return (self.num, self.num)

    def __len__(self) -> int:
        return self.num

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(i, j, label)`` int64 arrays of the labelled pairs, i < j, sorted by (i, j)."""
        n = max(self.num, 1)
        return self._keys // n, self._keys % n, self._labels.copy()

    def __getitem__(self, index):
        if not (isinstance(index, tuple) and len(index) == 2):
            raise TypeError("PairLabels: index with [i, j]")
        i, j = (np.asarray(v) for v in index)
        if i.dtype.kind not in "iu" or j.dtype.kind not in "iu":
            raise TypeError("PairLabels: indices must be integers")
        i, j = np.broadcast_arrays(i.astype(np.int64), j.astype(np.int64))
        if np.any((i < 0) | (i >= self.num) | (j < 0) | (j >= self.num)):
            raise IndexError(f"PairLabels: index out of range for {self.num} detections")
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        keys = lo * max(self.num, 1) + hi
        if len(self._keys):
            pos = np.minimum(np.searchsorted(self._keys, keys), len(self._keys) - 1)
            up = np.where((self._keys[pos] == keys) & (lo != hi), self._labels[pos], NONE)
        else:
            up = np.full(keys.shape, NONE, np.int64)
        out = np.where(i <= j, up, _MIRROR[up])
        return int(out) if out.ndim == 0 else out

    def __array__(self, dtype=None, copy=None):
        rel = np.full((self.num, self.num), NONE, np.int64)
        i, j, lab = self.pairs()
        rel[i, j], rel[j, i] = lab, _MIRROR[lab]
        return rel if dtype is None else rel.astype(dtype)

    def __repr__(self) -> str:
        return f"PairLabels(num={self.num}, labelled_pairs={len(self._keys)})"
