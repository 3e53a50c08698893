"""The simulator's object classes: shapes, sizes and masses of table-top things.

Every object is a rigid body made of one or more primitive geoms (boxes and cylinders) in its
own **body frame** (metres, origin at the centre of its bounding box, z up when it rests in its
nominal pose). Sizes and masses are those of everyday objects (a tea box, a toy block, a
ruler-like bar, a phone-sized plate, a can, a tape-roll disc, an L-shaped bracket).

The class names are ``labels.SIM_CLASSES`` (background first), the list ``data.classes = "sim"``
names. NumPy only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mtgrasp_jax.labels import SIM_CLASSES


@dataclass(frozen=True)
class Part:
    """One primitive geom of an object, in the object's body frame.

    kind: ``"box"`` (``size`` = half extents (3,)) or ``"cylinder"`` (``size`` = (radius,
    half height), axis along the part's local z); ``pos`` (3,) metres; ``quat`` (4,) w x y z.
    """

    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ObjectClass:
    """A class: its parts (nominal size), mass (kg) and base colour (RGB 0..1)."""

    name: str
    parts: tuple[Part, ...]
    mass: float
    colour: tuple[float, float, float]
    scale_range: tuple[float, float] = (0.9, 1.1)   # random uniform size factor per instance


def _box(hx, hy, hz, pos=(0.0, 0.0, 0.0)):
    return Part("box", (hx, hy, hz), pos)


OBJECT_CLASSES: dict[str, ObjectClass] = {c.name: c for c in (
    ObjectClass("box", (_box(0.045, 0.030, 0.025),), 0.15, (0.85, 0.25, 0.20)),
    ObjectClass("cube", (_box(0.022, 0.022, 0.022),), 0.08, (0.95, 0.75, 0.15)),
    ObjectClass("bar", (_box(0.100, 0.015, 0.0125),), 0.12, (0.20, 0.45, 0.85)),
    ObjectClass("plate", (_box(0.065, 0.035, 0.008),), 0.10, (0.25, 0.70, 0.35)),
    ObjectClass("cylinder", (Part("cylinder", (0.030, 0.040)),), 0.20, (0.75, 0.75, 0.80)),
    ObjectClass("disc", (Part("cylinder", (0.034, 0.011)),), 0.06, (0.60, 0.30, 0.70)),
    ObjectClass("l_shape", (_box(0.060, 0.016, 0.0125, (0.0, -0.029, 0.0)),
                            _box(0.016, 0.045, 0.0125, (-0.044, 0.016, 0.0))), 0.10,
                (0.95, 0.50, 0.10)),
)}
assert tuple(OBJECT_CLASSES) == SIM_CLASSES[1:], "labels.SIM_CLASSES and the shapes disagree"


@dataclass(frozen=True)
class ObjectInstance:
    """One object of a scene: its class, size factor, colour (RGB 0..1) and class id
    (index into ``SIM_CLASSES``)."""

    cls: str
    scale: float
    colour: tuple[float, float, float]
    parts: tuple[Part, ...] = field(default=())

    @property
    def class_id(self) -> int:
        return SIM_CLASSES.index(self.cls)

    @property
    def mass(self) -> float:
        return OBJECT_CLASSES[self.cls].mass * self.scale ** 3


def make_instance(cls: str, rng: np.random.Generator) -> ObjectInstance:
    """A random instance of class ``cls``: size factor in the class's range, colour = base
    colour with a small random shift."""
    c = OBJECT_CLASSES[cls]
    s = float(rng.uniform(*c.scale_range))
    colour = tuple(float(v) for v in np.clip(np.asarray(c.colour) + rng.normal(0, 0.06, 3),
                                             0.02, 0.98))
    parts = tuple(Part(p.kind, tuple(v * s for v in p.size), tuple(v * s for v in p.pos),
                       p.quat) for p in c.parts)
    return ObjectInstance(cls, s, colour, parts)


def part_points(part: Part, n_circle: int = 16) -> np.ndarray:
    """(P, 3) points on the part's outline (box corners; cylinder rim circles), body frame."""
    if part.kind == "box":
        hx, hy, hz = part.size
        pts = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1)
                        for sz in (-1, 1)])
    else:
        r, hh = part.size
        a = np.linspace(0, 2 * np.pi, n_circle, endpoint=False)
        ring = np.stack([r * np.cos(a), r * np.sin(a)], 1)
        pts = np.concatenate([np.c_[ring, np.full(n_circle, -hh)], np.c_[ring, np.full(n_circle,
                                                                                      hh)]])
    return pts + np.asarray(part.pos)


def object_points(obj: ObjectInstance) -> np.ndarray:
    """(P, 3) outline points of the whole object in its body frame (for amodal boxes)."""
    return np.concatenate([part_points(p) for p in obj.parts])


def half_extents(obj: ObjectInstance) -> np.ndarray:
    """(3,) half extents of the object's bounding box in its body frame (metres)."""
    return np.abs(object_points(obj)).max(0)
