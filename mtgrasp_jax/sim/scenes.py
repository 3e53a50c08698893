"""The seeded scene generator: objects dropped and settled by physics into three scene types.

Scene types (the paper's Table III):

* ``cluttered``: 4-7 objects side by side on the table, none on another;
* ``familiar``: familiar stacking, 2-5 objects dropped onto a small area, some on others;
* ``complex``: complex stacking, 6-9 objects dropped onto a small area, several on others.

An object is dropped from just above the current pile (stacking types) or at its own free spot
(cluttered), with a random yaw, and the scene settles after every drop. A draw is rejected and
drawn again (from the same random stream, so a seed still gives one scene) when an object left
the table or the camera's view, the support relations read from the contacts
(:mod:`.relations`) do not fit the type (cluttered: none; stacking: at least ``ceil(n / 3)``
objects lie on another) or have a cycle, an object shows fewer than ``MIN_VISIBLE_PIXELS``, or
an object that nothing lies on has no executable grasp rectangle (:mod:`.annotate`; something
hangs over it without touching it).

Determinism: scene ``index`` of type ``kind`` with seed ``seed`` comes from
``SeedSequence([seed, TYPE_CODE[kind], index])`` alone; MuJoCo is deterministic, so the same
call gives the same poses (bit for bit on one machine).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mtgrasp_jax.sim.objects import OBJECT_CLASSES, ObjectInstance, half_extents, make_instance
from mtgrasp_jax.sim.relations import has_cycle, support_pairs
from mtgrasp_jax.sim.world import World

SCENE_TYPES = ("cluttered", "familiar", "complex")
TYPE_CODE = {"cluttered": 0, "familiar": 1, "complex": 2}
NUM_OBJECTS = {"cluttered": (4, 7), "familiar": (2, 5), "complex": (6, 9)}
MAX_PER_CLASS = 2
CLUTTER_AREA = (0.17, 0.12)      # half extents (m) of the area where cluttered objects lie
PILE_SPREAD = {"familiar": 0.03, "complex": 0.04}   # std (m) of drop points around the pile
MIN_VISIBLE_PIXELS = 60
MAX_ATTEMPTS = 40
IMAGE_MARGIN = 2                 # px: every object's box lies this far inside the image


@dataclass
class Scene:
    """A settled scene: its ``objects`` (ObjectInstance), their world ``poses`` (N, 7) as
    ``(x, y, z, qw, qx, qy, qz)``, the ``target`` object index, and how it was made."""

    kind: str
    seed: int
    index: int
    objects: list[ObjectInstance]
    poses: np.ndarray
    target: int
    attempts: int = 1

    def build(self, shadows: bool = False) -> World:
        """A fresh World in this scene's settled state (after 0.1-0.5 s of simulation, so that
        the contacts carry their forces again)."""
        w = World(self.objects, shadows=shadows)
        for i, p in enumerate(self.poses):
            w.place(i, p[:3], p[3:])
        w.settle(max_time=0.5, min_time=0.1)
        return w


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _quat_mul(a, b) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _rest_orientation(obj: ObjectInstance, rng) -> tuple[np.ndarray, np.ndarray]:
    """A random resting orientation (quat) and the object's half extents in the world axes
    before the yaw (x, y horizontal, z up). Cylinders stand (70%) or lie on their side."""
    he = half_extents(obj)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    if obj.cls == "cylinder" and rng.random() < 0.3:
        q = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])  # axis along y
        he = np.array([he[0], he[2], he[1]])
    return _quat_mul(_yaw_quat(rng.uniform(-math.pi, math.pi)), q), he


def _footprint(xy, he, yaw_quat) -> np.ndarray:
    """(4, 2) corners of an object's footprint rectangle in the table plane."""
    qw, qz = yaw_quat[0], yaw_quat[3]
    yaw = 2 * math.atan2(qz, qw)
    c, s = math.cos(yaw), math.sin(yaw)
    r = np.array([[c, -s], [s, c]])
    return np.array([xy + r @ np.array([sx * he[0], sy * he[1]])
                     for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def _overlap(a, b, margin: float) -> bool:
    """Whether two convex quads (4, 2) overlap (separating axis test, grown by ``margin``)."""
    for poly in (a, b):
        for k in range(4):
            e = poly[(k + 1) % 4] - poly[k]
            n = np.array([-e[1], e[0]]) / (np.linalg.norm(e) + 1e-12)
            pa, pb = a @ n, b @ n
            if pa.max() + margin < pb.min() or pb.max() + margin < pa.min():
                return False
    return True


def _classes(n: int, rng) -> list[str]:
    names = list(OBJECT_CLASSES)
    out: list[str] = []
    while len(out) < n:
        c = names[int(rng.integers(len(names)))]
        if out.count(c) < MAX_PER_CLASS:
            out.append(c)
    return out


def _drop_stack(world: World, rng, spread: float) -> None:
    centre = rng.uniform(-0.04, 0.04, 2)
    for i, obj in enumerate(world.objects):
        quat, he = _rest_orientation(obj, rng)
        xy = centre + rng.normal(0.0, spread, 2)
        act = world.active()
        top = 0.0
        if act:
            pos = world.positions()
            top = max(pos[j, 2] + float(np.linalg.norm(half_extents(world.objects[j])))
                      for j in act)
        world.place(i, (xy[0], xy[1], top + he[2] + 0.01), quat)
        world.settle(max_time=1.5, min_time=0.15)


def _drop_clutter(world: World, rng) -> bool:
    feet = []
    for i, obj in enumerate(world.objects):
        quat, he = _rest_orientation(obj, rng)
        for _ in range(200):
            xy = rng.uniform(-1, 1, 2) * (np.asarray(CLUTTER_AREA) - he[:2].min())
            fp = _footprint(xy, he, quat)
            if np.all(np.abs(fp) <= np.asarray(CLUTTER_AREA) + 0.03) and not any(
                    _overlap(fp, f, 0.008) for f in feet):
                break
        else:
            return False
        feet.append(fp)
        world.place(i, (xy[0], xy[1], he[2] + 0.004), quat)
    world.settle(max_time=2.0)
    return True


def _acceptable(world: World, kind: str, camera, renderer) -> tuple[bool, np.ndarray | None]:
    """(ok, visible pixel counts) of the settled world for scene type ``kind``."""
    from mtgrasp_jax.sim.annotate import amodal_boxes, object_grasps

    act = world.active()
    pos = world.positions()
    if any(pos[i, 2] < 0.0 for i in act) or world.max_speed() > 0.05:
        return False, None
    boxes = amodal_boxes(world, camera, act, clip=False)
    h, w = camera.size
    m = IMAGE_MARGIN
    if np.any(boxes[:, :2] < m) or np.any(boxes[:, 2] > w - m) or np.any(boxes[:, 3] > h - m):
        return False, None
    pairs = support_pairs(world)
    if has_cycle(pairs):
        return False, None
    on_other = len({up for _, up in pairs})
    if kind == "cluttered" and pairs:
        return False, None
    if kind != "cluttered" and on_other < math.ceil(len(act) / 3):
        return False, None
    depth, seg = renderer.depth_segmentation()
    vis = np.array([(seg == i).sum() for i in act])
    if vis.min() < MIN_VISIBLE_PIXELS:
        return False, vis
    lower = {lo for lo, _ in pairs}
    for i in act:          # an object nothing lies on must have a grasp (none overhangs it)
        if i not in lower and not len(object_grasps(world, camera, i, seg, depth)):
            return False, vis
    return True, vis


def generate_scene(kind: str, seed: int, index: int = 0, renderer_factory=None) -> Scene:
    """Scene ``index`` of type ``kind`` (``SCENE_TYPES``) for ``seed``: see the module docstring.

    ``renderer_factory(world)``: opens a renderer with ``segmentation()`` (default
    :class:`~mtgrasp_jax.sim.camera.SimRenderer`), for the visibility check.
    Raises RuntimeError when no acceptable scene came out of ``MAX_ATTEMPTS`` draws.
    """
    from mtgrasp_jax.sim.camera import SimCamera, SimRenderer

    if kind not in TYPE_CODE:
        raise ValueError(f"scene type: expected one of {SCENE_TYPES}, got {kind!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), TYPE_CODE[kind], int(index)]))
    camera = SimCamera.default()
    lo, hi = NUM_OBJECTS[kind]
    factory = renderer_factory or (lambda w: SimRenderer(w, camera))
    for attempt in range(1, MAX_ATTEMPTS + 1):
        n = int(rng.integers(lo, hi + 1))
        objects = [make_instance(c, rng) for c in _classes(n, rng)]
        world = World(objects)
        if kind == "cluttered":
            if not _drop_clutter(world, rng):
                continue
        else:
            _drop_stack(world, rng, PILE_SPREAD[kind])
        world.settle(max_time=1.0)
        renderer = factory(world)
        try:
            ok, vis = _acceptable(world, kind, camera, renderer)
        finally:
            renderer.close()
        if not ok:
            continue
        poses = np.array([world.data.qpos[a:a + 7] for a in world.qpos_adr])
        target = int(rng.integers(n))
        return Scene(kind, int(seed), int(index), objects, poses, target, attempt)
    raise RuntimeError(f"no acceptable {kind} scene in {MAX_ATTEMPTS} draws "
                       f"(seed {seed}, index {index})")
