"""Ground-truth support relations read from the settled contacts: who rests on whom.

A contact between two objects is a **support** contact when its normal is within
``MAX_TILT_DEG`` of vertical and it carries a normal force above ``MIN_FORCE`` newtons; the
object on the upper side of the normal lies on the other. Only direct contacts count (a tower
A on B on C gives "A on B" and "B on C"; the planner walks the chain). Contacts with the table,
the floor or the gripper give no relation. Side contacts (two boxes touching face to face on the
table, an object leaning on a wall-like side) are not support.

Relation matrices follow docs/conventions.md: ``rel[i, j] = PARENT`` when j lies on i,
``CHILD`` when i lies on j, ``NONE`` otherwise (mirrored, NONE diagonal).
"""

from __future__ import annotations

import numpy as np

from mtgrasp_jax.labels import CHILD, NONE, PARENT
from mtgrasp_jax.sim.world import World

MAX_TILT_DEG = 60.0   # a support contact's normal is at most this far from vertical
MIN_FORCE = 0.02      # N


def support_pairs(world: World) -> set[tuple[int, int]]:
    """``{(lower, upper)}``: object ``upper`` rests on object ``lower`` (object indices)."""
    mj = world.mj
    d = world.data
    force = np.zeros(6)
    cos_max = np.cos(np.radians(MAX_TILT_DEG))
    pairs = set()
    for k in range(d.ncon):
        c = d.contact[k]
        a, b = int(world.geom_object[c.geom1]), int(world.geom_object[c.geom2])
        if a < 0 or b < 0 or a == b:
            continue
        nz = float(c.frame[2])          # the normal points from geom1 to geom2
        if abs(nz) < cos_max:
            continue
        mj.mj_contactForce(world.model, d, k, force)
        if force[0] < MIN_FORCE:
            continue
        pairs.add((a, b) if nz > 0 else (b, a))
    return pairs


def relation_matrix(pairs, objects) -> np.ndarray:
    """(N, N) int relation matrix over ``objects`` (a list of object indices; row/column k is
    object ``objects[k]``) from ``(lower, upper)`` pairs."""
    pos = {int(o): k for k, o in enumerate(objects)}
    n = len(pos)
    rel = np.full((n, n), NONE, np.int64)
    for lo, up in pairs:
        if lo in pos and up in pos:
            rel[pos[lo], pos[up]] = PARENT
            rel[pos[up], pos[lo]] = CHILD
    return rel


def has_cycle(pairs) -> bool:
    """Whether the "lies on" graph of ``(lower, upper)`` pairs has a cycle (also a 2-cycle)."""
    graph: dict[int, set[int]] = {}
    for lo, up in pairs:
        graph.setdefault(up, set()).add(lo)
    state: dict[int, int] = {}

    def visit(v) -> bool:
        state[v] = 1
        for w in graph.get(v, ()):
            if state.get(w) == 1 or (w not in state and visit(w)):
                return True
        state[v] = 2
        return False

    return any(v not in state and visit(v) for v in list(graph))
