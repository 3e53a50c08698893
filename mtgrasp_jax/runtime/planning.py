"""What to grasp next, given the manipulation relationship tree and a target (paper "Grasping").

Rules (the paper's grasping procedure), with the deterministic choices this module makes:

* Target given by class (a class id ``int`` or a class name ``str``): among the detections of
  that class, the highest-scoring one is the target (ties: lowest index). A detection index is
  given with the keyword ``target_index=`` instead (ints are class ids, never indices).
* Target visible and nothing lies on it: grasp the target.
* Target visible but covered: walk up from the target, at each step to the highest-scoring object
  lying on the current one (ties: lowest index), until reaching a leaf; grasp that leaf.
* Target not detected: grasp the highest-scoring leaf (ties: lowest index) to uncover it; the
  caller re-detects after each grasp.
* No target (``target=None`` and no ``target_index``): the highest-scoring leaf (clearing).

NumPy only.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mtgrasp_jax.runtime.relation_tree import RelationTree


class PlanStep(NamedTuple):
    """The object to grasp next (detection index) and why, in words."""

    index: int
    reason: str


def _best(tree: RelationTree, candidates) -> int:
    """Highest score, ties to the lowest index."""
    cands = sorted(candidates)
    return max(cands, key=lambda i: (float(tree.scores[i]), -i))


def resolve_target(tree: RelationTree, target=None, *, target_index: int | None = None,
                   exclude=()) -> int | None:
    """The detection index of the target, or None when it is not detected (or not given).

    Args:
      tree: the relationship tree (carries classes, class names and scores).
      target: a class id (int) or class name (str); the highest-scoring detection of the class
        not in ``exclude`` is returned. Unknown class names raise ValueError.
      target_index: a detection index instead (mutually exclusive with ``target``).
      exclude: detection indices already removed.
    """
    if target is not None and target_index is not None:
        raise ValueError("give either target (class id or name) or target_index, not both")
    if target_index is not None:
        t = int(target_index)
        if not 0 <= t < tree.num_objects:
            raise ValueError(f"target_index {t} out of range for {tree.num_objects} detections")
        if t in set(exclude):
            raise ValueError(f"target_index {t} was already removed")
        return t
    if target is None:
        return None
    if tree.classes is None:
        raise ValueError("the tree has no classes; build it with classes to target by class")
    if isinstance(target, str):
        names = tree.class_names or ()
        if target not in names:
            raise ValueError(f"unknown class name {target!r}; known: {list(names)}")
        cid = names.index(target)
    elif isinstance(target, (int, np.integer)) and not isinstance(target, bool):
        cid = int(target)
    else:
        raise TypeError(f"target must be a class id (int) or class name (str), got {target!r}")
    ex = set(exclude)
    cands = [i for i in np.flatnonzero(tree.classes == cid).tolist() if i not in ex]
    return _best(tree, cands) if cands else None


def _target_text(tree: RelationTree, target) -> str:
    if isinstance(target, str):
        return repr(target)
    if tree.class_names is not None and 0 <= int(target) < len(tree.class_names):
        return f"class {int(target)} ({tree.class_names[int(target)]!r})"
    return f"class {int(target)}"


def next_object(tree: RelationTree, target=None, *, target_index: int | None = None,
                exclude=()) -> PlanStep:
    """The object to grasp next (module docstring for the rules).

    Args:
      tree: the relationship tree of the current detections.
      target: class id (int) or class name (str) of the target, or None.
      target_index: the target's detection index instead of a class.
      exclude: detection indices to treat as already removed (for planning ahead without
        re-detecting; :func:`grasp_order` uses it).
    Returns: :class:`PlanStep` ``(index, reason)``.
    Raises: ValueError when no object is left.
    """
    ex = set(int(i) for i in exclude)
    active = [i for i in range(tree.num_objects) if i not in ex]
    if not active:
        raise ValueError("no objects left to grasp")
    t = resolve_target(tree, target, target_index=target_index, exclude=ex)

    def on_top(i: int) -> list[int]:
        return [c for c in tree.children[i] if c not in ex]

    if t is None:
        leaf = _best(tree, [i for i in active if not on_top(i)])
        if target is None:
            why = "no target given"
        else:
            why = f"target {_target_text(tree, target)} is not detected"
        return PlanStep(leaf, f"{why}; grasp the highest-scoring free object {tree.label(leaf)} "
                              "(nothing lies on it) and look again")
    if not on_top(t):
        return PlanStep(t, f"target {tree.label(t)} is free (nothing lies on it): grasp it")
    path = [t]
    while on_top(path[-1]):
        path.append(_best(tree, on_top(path[-1])))
    chain = ", ".join(f"{tree.label(b)} lies on {tree.label(a)}" for a, b in zip(path, path[1:],
                                                                                     strict=False))
    return PlanStep(path[-1], f"target {tree.label(t)} is covered: {chain}; grasp the free "
                              f"object {tree.label(path[-1])} first")


def grasp_order(tree: RelationTree, target=None, *, target_index: int | None = None) -> list[int]:
    """The whole predicted grasp order: repeated :func:`next_object`, removing each pick.

    Without a target (or with a target that is not detected): a topological order of all objects
    that always takes the highest-scoring free object (a leaf of what is left). With a detected
    target: the picks up to and including the target (the target is resolved once, up front).
    """
    t = resolve_target(tree, target, target_index=target_index)
    order: list[int] = []
    while len(order) < tree.num_objects:
        step = next_object(tree, target_index=t, exclude=order)
        order.append(step.index)
        if step.index == t:
            break
    return order
