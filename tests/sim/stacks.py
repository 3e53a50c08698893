"""Hand-built scenes for the simulator tests (importable from the tests)."""

import numpy as np


def instance(cls, scale=1.0, colour=(0.5, 0.5, 0.5)):
    """An ObjectInstance of ``cls`` at a fixed size (no randomness)."""
    from mtgrasp_jax.sim.objects import OBJECT_CLASSES, ObjectInstance, Part

    c = OBJECT_CLASSES[cls]
    parts = tuple(Part(p.kind, tuple(v * scale for v in p.size), tuple(v * scale for v in p.pos),
                       p.quat) for p in c.parts)
    return ObjectInstance(cls, scale, colour, parts)


def settled_world(objects, positions, yaws=None, seconds=2.0):
    """A World with ``objects`` placed at ``positions`` ((N, 3) m) and settled."""
    from mtgrasp_jax.sim.world import World

    w = World(objects)
    for i, p in enumerate(positions):
        yaw = 0.0 if yaws is None else yaws[i]
        w.place(i, p, (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)))
    w.settle(max_time=seconds, min_time=0.5)
    return w


def cube_on_bar_scene(target: int = 0):
    """A Scene: a cube resting on one end of a bar (object 0: bar, 1: cube), ``target`` as
    given."""
    from mtgrasp_jax.sim.scenes import Scene

    objs = [instance("bar", colour=(0.2, 0.4, 0.8)), instance("cube", colour=(0.9, 0.8, 0.1))]
    w = settled_world(objs, [(0.0, 0.0, 0.013), (0.06, 0.0, 0.05)])
    poses = np.array([w.data.qpos[a:a + 7] for a in w.qpos_adr])
    return Scene("familiar", 0, 0, objs, poses, target), w
