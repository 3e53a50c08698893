"""The manipulation relationship tree, built from the network's pairwise relation probabilities.

Relation ids are those of :mod:`mtgrasp_jax.labels`: for an ordered pair ``(i, j)``,
``probs[i, j, PARENT]`` = P(i is the parent of j) = P(j lies on i), ``probs[i, j, CHILD]`` =
P(i lies on j), ``probs[i, j, NONE]`` = P(no relation).

An :class:`Edge` ``(parent, child)`` means **child lies on parent** (the child must be removed
before the parent can be grasped). Leaves are objects nothing lies on; they can be grasped now.
Roots are objects that lie on nothing (on the table).

Building the tree (:func:`build_relation_tree`):

1. Per unordered pair ``{i, j}`` (``combine="average"``, the default, as for the evaluated
   predictions: ``labels.combine_directions``), the two directions are averaged into one
   distribution for ``(i, j)``:
   ``q[PARENT] = (p[i,j,PARENT] + p[j,i,CHILD]) / 2``, ``q[CHILD] = (p[i,j,CHILD] +
   p[j,i,PARENT]) / 2``, ``q[NONE] = (p[i,j,NONE] + p[j,i,NONE]) / 2``. The pair's class is the
   argmax of ``q`` (an exact tie goes to NONE, then PARENT): PARENT gives the edge "j on i",
   CHILD the edge "i on j", each with confidence ``q[class]``. When the two directions' own
   argmaxes claimed opposite edges ("parent and child at once"), the claim the average overrules
   is reported in ``dropped`` (reason ``"parent_and_child"``).
   With ``combine="directional"`` every ordered pair votes on its own (argmax of ``p[i, j]``,
   confidence = that probability); the same edge claimed from both sides is kept once (highest
   confidence); opposite claims are settled in step 2.
2. Candidate edges are processed in decreasing confidence (ties: by (parent, child)). An edge is
   dropped when its confidence is below ``min_confidence`` (``"low_confidence"``), when its
   reverse was already accepted (``"parent_and_child"``), or when it would close a cycle with the
   edges already accepted (``"cycle"``); otherwise it is accepted. So a cycle is always broken at
   its least confident edge, and the result is acyclic (a DAG: an object may lie on several).

NumPy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mtgrasp_jax.labels import CHILD, NONE, NUM_RELATIONS, PARENT
from mtgrasp_jax.labels import combine_directions as labels_combine_directions

_TIE_ORDER = np.array([NONE, PARENT, CHILD])  # argmax over this order: ties go to NONE, PARENT


@dataclass(frozen=True)
class Edge:
    """``child`` lies on ``parent`` (detection indices), with the confidence it was accepted at."""

    parent: int
    child: int
    confidence: float

    def __str__(self) -> str:
        return f"{self.child} on {self.parent} (p={self.confidence:.2f})"


@dataclass(frozen=True)
class DroppedEdge:
    """A predicted edge "child lies on parent" that was not accepted, and why.

    ``reason`` is one of ``"parent_and_child"``, ``"cycle"``, ``"low_confidence"``; ``detail``
    says which accepted edges it conflicts with.
    """

    parent: int
    child: int
    confidence: float
    reason: str
    detail: str = ""

    def __str__(self) -> str:
        s = f"{self.child} on {self.parent} (p={self.confidence:.2f}): {self.reason}"
        return s + (f" ({self.detail})" if self.detail else "")


@dataclass
class RelationTree:
    """An acyclic manipulation relationship graph over ``num_objects`` detections.

    Attributes:
      num_objects: N.
      edges: accepted edges, in the order accepted (decreasing confidence).
      dropped: rejected edges with reasons (module docstring).
      parents: ``parents[i]``: the objects ``i`` lies on (sorted).
      children: ``children[i]``: the objects lying on ``i`` (sorted).
      leaves: objects nothing lies on (grasp-able now), ascending.
      roots: objects lying on nothing, ascending.
      scores: (N,) detection scores, used for deterministic choices (zeros when unknown).
      classes: (N,) class ids or None.
      class_names: the list ``classes`` indexes, or None.
    """

    num_objects: int
    edges: list[Edge]
    dropped: list[DroppedEdge]
    parents: list[list[int]]
    children: list[list[int]]
    leaves: list[int]
    roots: list[int]
    scores: np.ndarray
    classes: np.ndarray | None = None
    class_names: tuple[str, ...] | None = None

    def is_leaf(self, i: int) -> bool:
        return not self.children[i]

    def above(self, i: int) -> set[int]:
        """All objects lying on ``i``, directly or through others."""
        out: set[int] = set()
        stack = list(self.children[i])
        while stack:
            c = stack.pop()
            if c not in out:
                out.add(c)
                stack.extend(self.children[c])
        return out

    def name(self, i: int) -> str:
        """Class name of object ``i`` ('object' when classes are unknown)."""
        if self.classes is None:
            return "object"
        cid = int(self.classes[i])
        if self.class_names is None or not 0 <= cid < len(self.class_names):
            return f"class {cid}"
        return self.class_names[cid]

    def label(self, i: int) -> str:
        """E.g. ``'2 cup (0.93)'``: index, class name, score."""
        return f"{i} {self.name(i)} ({float(self.scores[i]):.2f})"

    def render(self) -> str:
        """A text picture: the table, objects on it, objects on those, ...; then dropped edges.

        An object lying on several others is drawn under each, expanded only the first time.
        """
        conf = {(e.parent, e.child): e.confidence for e in self.edges}
        lines = [f"manipulation relationship tree: {self.num_objects} objects "
                 f"(x on y = x lies on y; leaves are grasped first)", "table"]
        seen: set[int] = set()

        def draw(i: int, prefix: str, last: bool, parent: int | None):
            tag = " [leaf]" if self.is_leaf(i) else ""
            p = "" if parent is None else f" p={conf[(parent, i)]:.2f}"
            again = " (see above)" if i in seen and self.children[i] else ""
            lines.append(f"{prefix}{'`-- ' if last else '|-- '}{self.label(i)}{tag}{p}{again}")
            if i in seen:
                return
            seen.add(i)
            kids = self.children[i]
            for k, c in enumerate(kids):
                draw(c, prefix + ("    " if last else "|   "), k == len(kids) - 1, i)

        for k, r in enumerate(self.roots):
            draw(r, "", k == len(self.roots) - 1, None)
        if self.dropped:
            lines.append("dropped edges:")
            lines.extend(f"  {d}" for d in self.dropped)
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.render()


def combine_directions(relation_probs) -> np.ndarray:
    """Average each ordered pair with its mirror: ``q[i, j] = (p[i, j] + mirror(p[j, i])) / 2``.

    ``mirror`` swaps the PARENT and CHILD entries, so ``q[j, i] == mirror(q[i, j])`` exactly.
    Args: relation_probs (N, N, 3). Returns (N, N, 3); the diagonal is meaningless.
    """
    return labels_combine_directions(np.asarray(relation_probs, dtype=np.float64))


def _argmax_rel(q) -> np.ndarray:
    """Relation class of (..., 3) probabilities; exact ties go to NONE, then PARENT."""
    return _TIE_ORDER[np.argmax(q[..., _TIE_ORDER], axis=-1)]


def _claim(i: int, j: int, rel: int) -> tuple[int, int] | None:
    """The edge (parent, child) claimed by relation ``rel`` of the ordered pair (i, j)."""
    if rel == PARENT:
        return (i, j)
    if rel == CHILD:
        return (j, i)
    return None


def _path(children: list[set[int]], src: int, dst: int) -> list[int] | None:
    """A path src -> ... -> dst following children links, or None."""
    prev = {src: src}
    stack = [src]
    while stack:
        a = stack.pop()
        if a == dst:
            out = [a]
            while out[-1] != src:
                out.append(prev[out[-1]])
            return out[::-1]
        for b in sorted(children[a]):
            if b not in prev:
                prev[b] = a
                stack.append(b)
    return None


def build_relation_tree(relation_probs, scores=None, classes=None, class_names=None,
                        combine: str = "average", min_confidence: float = 0.0) -> RelationTree:
    """Build the manipulation relationship tree (module docstring for the rules).

    Args:
      relation_probs: (N, N, 3) probabilities of ordered pairs with the ids of
        :mod:`mtgrasp_jax.labels` (``[i, j, PARENT]`` = P(j lies on i)); the diagonal is ignored.
      scores: optional (N,) detection scores (kept for planning's tie-breaking and the text).
      classes, class_names: optional class ids (N,) and names (for targets given by class).
      combine: ``"average"`` (both directions averaged per pair) or ``"directional"``.
      min_confidence: edges below this confidence are dropped as ``"low_confidence"``.
    Returns: a :class:`RelationTree`.
    """
    p = np.asarray(relation_probs, dtype=np.float64)
    n = p.shape[0] if p.size else 0
    p = p.reshape(n, n, NUM_RELATIONS)
    scores = np.zeros(n) if scores is None else np.asarray(scores, dtype=np.float64).reshape(n)
    if classes is not None:
        classes = np.asarray(classes, dtype=np.int64).reshape(n)

    candidates: dict[tuple[int, int], float] = {}
    dropped: list[DroppedEdge] = []
    raw = _argmax_rel(p)
    if combine == "average":
        q = combine_directions(p)
        pred = _argmax_rel(q)
        for i in range(n):
            for j in range(i + 1, n):
                edge = _claim(i, j, int(pred[i, j]))
                if edge is not None:
                    candidates[edge] = float(q[i, j, pred[i, j]])
                c_ij = _claim(i, j, int(raw[i, j]))
                c_ji = _claim(j, i, int(raw[j, i]))
                if c_ij is not None and c_ji is not None and c_ij != c_ji:
                    kept = "no relation" if edge is None else f"{edge[1]} on {edge[0]}"
                    for c, conf in ((c_ij, p[i, j, raw[i, j]]), (c_ji, p[j, i, raw[j, i]])):
                        if c != edge:
                            dropped.append(DroppedEdge(
                                c[0], c[1], float(conf), "parent_and_child",
                                f"the two directions disagree; their average says {kept}"))
    elif combine == "directional":
        for i in range(n):
            for j in range(n):
                edge = _claim(i, j, int(raw[i, j])) if i != j else None
                if edge is not None:
                    conf = float(p[i, j, raw[i, j]])
                    candidates[edge] = max(conf, candidates.get(edge, -np.inf))
    else:
        raise ValueError(f"combine must be 'average' or 'directional', got {combine!r}")

    children: list[set[int]] = [set() for _ in range(n)]
    edges: list[Edge] = []
    for (a, b), conf in sorted(candidates.items(), key=lambda kv: (-kv[1], kv[0])):
        if conf < min_confidence:
            dropped.append(DroppedEdge(a, b, conf, "low_confidence",
                                       f"below min_confidence={min_confidence}"))
        elif a in children[b]:
            dropped.append(DroppedEdge(a, b, conf, "parent_and_child",
                                       f"conflicts with the accepted edge {a} on {b}"))
        else:
            cyc = _path(children, b, a)  # b is already below a: adding "b on a" closes a cycle
            if cyc is not None:
                chain = " on ".join(str(x) for x in [b, *cyc[::-1]])
                dropped.append(DroppedEdge(a, b, conf, "cycle",
                                           f"would close the cycle {chain}"))
            else:
                children[a].add(b)
                edges.append(Edge(a, b, conf))

    parents: list[list[int]] = [[] for _ in range(n)]
    for e in edges:
        parents[e.child].append(e.parent)
    parents = [sorted(x) for x in parents]
    kids = [sorted(x) for x in children]
    return RelationTree(
        num_objects=n, edges=edges, dropped=dropped, parents=parents, children=kids,
        leaves=[i for i in range(n) if not kids[i]], roots=[i for i in range(n) if not parents[i]],
        scores=scores, classes=classes,
        class_names=None if class_names is None else tuple(class_names))


def tree_from_detections(detections, combine: str = "average",
                         min_confidence: float = 0.0) -> RelationTree:
    """:func:`build_relation_tree` on a :class:`~mtgrasp_jax.runtime.detections.Detections`."""
    return build_relation_tree(detections.relation_probs, detections.scores, detections.classes,
                               detections.class_names, combine=combine,
                               min_confidence=min_confidence)
