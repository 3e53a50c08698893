"""The synthetic scenes' objects: shapes, grasps fitted to their masks, and the scene layout.

Part of the generator of ``data/synthetic.py`` (whose docstring states the ground-truth rules
these functions implement). Every random draw comes from the ``np.random.Generator`` passed in,
in a fixed order: changing the order of the draws changes every generated scene.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from mtgrasp_jax.geometry.grasps import normalize_angle, rect_to_corners
from mtgrasp_jax.labels import CHILD, NONE, PARENT, SYNTHETIC_CLASSES

MIN_VISIBLE_FRACTION = 0.5   # of an object's mask that must stay visible
MAX_GRASP_COVER = 0.2        # of a grasp rectangle that objects on top may cover
MIN_GRASPS = 2               # per object
STACK_PROBABILITY = 0.6      # share of placements aimed at an earlier object


# ----------------------------------------------------------------------------------------------
# Shapes: polygons in a local frame (centre at the origin, x along the major axis), plus grasp
# candidates (local centre, local opening angle in degrees).


def _circle(r, n=48, cx=0.0, cy=0.0, rx=None):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rx = r if rx is None else rx
    return np.stack([cx + rx * np.cos(t), cy + r * np.sin(t)], axis=1)


def _shape(name, rng, s):
    """Returns (outer polygon (P, 2), holes (list), candidates [(x, y, theta_deg)])."""
    u = rng.uniform
    holes = []
    if name == "bar":
        length = u(75, 140) * s
        width = max(u(0.17, 0.3) * length, 15 * s)
        poly = np.array([[-length / 2, -width / 2], [length / 2, -width / 2],
                         [length / 2, width / 2], [-length / 2, width / 2]])
        cands = [(t * length, 0.0, 90.0) for t in np.linspace(-0.38, 0.38, 5)]
    elif name == "disc":
        r = u(26, 50) * s
        poly = _circle(r)
        a0 = u(0, 30)
        cands = [(0.0, 0.0, a0 + 30 * k) for k in range(6)]
    elif name == "ring":
        r_out = u(30, 58) * s
        r_in = r_out * u(0.45, 0.62)
        poly = _circle(r_out)
        holes = [_circle(r_in)]
        a0 = u(0, 60)
        rm = 0.5 * (r_out + r_in)
        cands = [(rm * math.cos(math.radians(a)), rm * math.sin(math.radians(a)), a)
                 for a in a0 + 60 * np.arange(6)]
    elif name == "triangle":
        r = u(38, 70) * s
        angs = np.radians(np.array([-90.0, 30.0, 150.0]) + rng.uniform(-12, 12, 3))
        rad = r * rng.uniform(0.85, 1.1, 3)
        poly = np.stack([rad * np.cos(angs), rad * np.sin(angs)], axis=1)
        poly -= poly.mean(axis=0)
        cands = []
        for i in range(3):
            a, b, c = poly[i], poly[(i + 1) % 3], poly[(i + 2) % 3]
            th = math.degrees(math.atan2(b[1] - a[1], b[0] - a[0]))
            for f in (0.5, 0.68):
                p, q = a + f * (c - a), b + f * (c - b)
                m = 0.5 * (p + q)
                cands.append((m[0], m[1], th))
    elif name == "cross":
        arm = u(36, 68) * s
        w = max(u(0.42, 0.6) * arm, 15 * s) / 2
        poly = np.array([[w, -w], [arm, -w], [arm, w], [w, w], [w, arm], [-w, arm],
                         [-w, w], [-arm, w], [-arm, -w], [-w, -w], [-w, -arm], [w, -arm]])
        cands = []
        for k in range(4):
            a = math.radians(90 * k)
            for d in (0.62, 0.82):
                cands.append((d * arm * math.cos(a), d * arm * math.sin(a), 90 * k + 90))
    elif name == "l_shape":
        l1 = u(65, 130) * s
        l2 = l1 * u(0.55, 0.95)
        t = max(u(0.22, 0.33) * l2, 15 * s)
        poly = np.array([[0, 0], [l1, 0], [l1, t], [t, t], [t, l2], [0, l2]], dtype=float)
        cands = [(f * l1, t / 2, 90.0) for f in (0.45, 0.65, 0.85)]
        cands += [(t / 2, f * l2, 0.0) for f in (0.5, 0.7, 0.88)]
        off = np.array([l1 / 2, l2 / 2])
        poly -= off
        cands = [(x - off[0], y - off[1], th) for x, y, th in cands]
    elif name == "ellipse":
        a = u(38, 70) * s
        b = a * u(0.42, 0.68)
        poly = _circle(b, rx=a)
        cands = [(t * a, 0.0, 90.0) for t in np.linspace(-0.5, 0.5, 5)]
    elif name == "star":
        r_out = u(40, 68) * s
        r_in = r_out * u(0.45, 0.55)
        a0 = u(0, 72)
        angs = np.radians(a0 + 36 * np.arange(10))
        rad = np.where(np.arange(10) % 2 == 0, r_out, r_in)
        poly = np.stack([rad * np.cos(angs), rad * np.sin(angs)], axis=1)
        cands = []
        for k in range(5):
            a = math.radians(a0 + 72 * k)
            rho = 0.5 * (r_in + r_out) * 0.85
            cands.append((rho * math.cos(a), rho * math.sin(a), a0 + 72 * k + 90))
    else:
        raise ValueError(f"unknown synthetic shape {name!r}")
    return poly.astype(np.float64), holes, cands


# ----------------------------------------------------------------------------------------------
# Geometry helpers on masks.


def _mask_lookup(mask, pts):
    """mask (H, W) bool; pts (..., 2) float xy -> (...,) bool (False outside the image)."""
    h, w = mask.shape
    xi = np.floor(pts[..., 0]).astype(np.int64)
    yi = np.floor(pts[..., 1]).astype(np.int64)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(xi.shape, dtype=bool)
    out[inside] = mask[yi[inside], xi[inside]]
    return out


def _run_through_zero(mask, c, u_dir, reach, step=0.5):
    """Extent [s0, s1] of the mask run along c + s u that contains s = 0, or None."""
    ss = np.arange(-reach, reach + step, step)
    pts = c[None, :] + ss[:, None] * u_dir[None, :]
    on = _mask_lookup(mask, pts)
    i0 = int(np.argmin(np.abs(ss)))
    if not on[i0]:
        return None
    lo = i0
    while lo > 0 and on[lo - 1]:
        lo -= 1
    hi = i0
    while hi < len(ss) - 1 and on[hi + 1]:
        hi += 1
    return ss[lo], ss[hi]


def _fit_grasp(mask, c, theta, reach, s, rng):
    """Fit a grasp rectangle to ``mask`` at centre guess c (xy) and opening angle theta (deg).

    Returns (cx, cy, w, h, theta) or None when the object cannot be gripped there.
    """
    t = math.radians(theta)
    u_dir = np.array([math.cos(t), math.sin(t)])
    v_dir = np.array([-u_dir[1], u_dir[0]])
    run = _run_through_zero(mask, c, u_dir, reach)
    if run is None:
        return None
    w0 = run[1] - run[0]
    if w0 < 6 * s:
        return None
    h = float(np.clip(rng.uniform(0.35, 0.55) * w0, 8 * s, 22 * s))
    lo, hi = run
    for o in (-0.5 * h, 0.5 * h):
        r = _run_through_zero(mask, c + o * v_dir, u_dir, reach)
        if r is not None:
            lo, hi = min(lo, r[0]), max(hi, r[1])
    span = hi - lo
    margin = max(3.0 * s, 0.12 * span)
    w = span + 2 * margin
    centre = c + 0.5 * (lo + hi) * u_dir
    # The jaws (a thin band just inside each short edge) must not land on the object.
    band = np.linspace(0.5 * w - 0.6 * margin, 0.5 * w, 3)
    offs = np.linspace(-0.5 * h, 0.5 * h, 5)
    sgrid = np.concatenate([band, -band])
    pts = (centre[None, None, :] + sgrid[:, None, None] * u_dir[None, None, :]
           + offs[None, :, None] * v_dir[None, None, :])
    if _mask_lookup(mask, pts).any():
        return None
    return (float(centre[0]), float(centre[1]), float(w), float(h),
            float(normalize_angle(theta)))


def _grasp_samples(grasp):
    """A 9 x 5 grid of points inside a grasp rectangle: (45, 2)."""
    cx, cy, w, h, th = grasp
    t = math.radians(th)
    u_dir = np.array([math.cos(t), math.sin(t)])
    v_dir = np.array([-u_dir[1], u_dir[0]])
    a = np.linspace(-0.45, 0.45, 9) * w
    b = np.linspace(-0.4, 0.4, 5) * h
    pts = (np.array([cx, cy])[None, None, :] + a[:, None, None] * u_dir
           + b[None, :, None] * v_dir)
    return pts.reshape(-1, 2)


# ----------------------------------------------------------------------------------------------
# Scene layout.


class SceneObject:
    __slots__ = ("cls", "mask", "area", "bbox", "grasps", "samples", "colour", "texture")


def _place_object(rng, cls_name, h, w, s, objs, covers, stack):
    """Try to place one object (near a visible part of an earlier one if ``stack``).

    Returns a SceneObject (not yet committed) or None.
    """
    poly, holes, cands = _shape(cls_name, rng, s)
    phi = rng.uniform(0, 360)
    rot = np.array([[math.cos(math.radians(phi)), -math.sin(math.radians(phi))],
                    [math.sin(math.radians(phi)), math.cos(math.radians(phi))]])
    rpoly = poly @ rot.T
    pad = 4 * s + 2
    xmin, ymin = rpoly.min(axis=0)
    xmax, ymax = rpoly.max(axis=0)
    lo_x, hi_x = pad - xmin, w - pad - xmax
    lo_y, hi_y = pad - ymin, h - pad - ymax
    if lo_x > hi_x or lo_y > hi_y:
        return None
    if stack:
        j = int(rng.integers(len(objs)))
        vis = objs[j].mask & ~covers[j]
        ys, xs = np.nonzero(vis)
        if len(xs) == 0:
            return None
        k = int(rng.integers(len(xs)))
        size = max(xmax - xmin, ymax - ymin)
        cx = xs[k] + rng.uniform(-0.35, 0.35) * size
        cy = ys[k] + rng.uniform(-0.35, 0.35) * size
        cx, cy = float(np.clip(cx, lo_x, hi_x)), float(np.clip(cy, lo_y, hi_y))
    else:
        cx, cy = rng.uniform(lo_x, hi_x), rng.uniform(lo_y, hi_y)
    centre = np.array([cx, cy])
    mask8 = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask8, [np.round((rpoly + centre) * 16).astype(np.int32)], 1,
                 lineType=cv2.LINE_8, shift=4)
    for hole in holes:
        cv2.fillPoly(mask8, [np.round((hole @ rot.T + centre) * 16).astype(np.int32)], 0,
                     lineType=cv2.LINE_8, shift=4)
    mask = mask8.astype(bool)
    area = int(mask.sum())
    if area < 300 * s * s:
        return None
    ys, xs = np.nonzero(mask)
    o = SceneObject()
    o.cls = cls_name
    o.mask = mask
    o.area = area
    o.bbox = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
    reach = float(max(xmax - xmin, ymax - ymin))
    grasps = []
    for lx, ly, lth in cands:
        c = rot @ np.array([lx, ly]) + centre
        g = _fit_grasp(mask, c, lth + phi, reach, s, rng)
        if g is None:
            continue
        corners = rect_to_corners(np.array(g))
        if corners.min() < 0 or corners[:, 0].max() > w or corners[:, 1].max() > h:
            continue
        grasps.append(g)
    if len(grasps) < MIN_GRASPS:
        return None
    o.grasps = np.array(grasps, dtype=np.float64)
    o.samples = np.stack([_grasp_samples(g) for g in grasps])  # (G, 45, 2)
    return o


def _grasp_ok(obj, cover):
    """(G,) bool: the grasp rectangle is at most MAX_GRASP_COVER covered by ``cover``."""
    return _mask_lookup(cover, obj.samples).mean(axis=1) <= MAX_GRASP_COVER


def layout(rng, h, w, n_target, s):
    """Place up to n_target objects. Returns (objects, relations (N, N) PARENT/CHILD/NONE)."""
    names = SYNTHETIC_CLASSES[1:]
    objs: list[SceneObject] = []
    # covers[i]: union of the masks drawn after object i (what lies on top of it).
    covers: list[np.ndarray] = []
    tries = 0
    cls_name, cls_tries = None, 0
    while len(objs) < n_target and tries < 40 * n_target:
        tries += 1
        # Keep trying the same class (and the same intent to stack) for a while so that
        # classes that are harder to fit (large crosses, stars) and stacks, which are harder
        # to fit than free placements, are not under-represented.
        if cls_name is None or cls_tries >= 12:
            cls_name, cls_tries = names[int(rng.integers(len(names)))], 0
            stack = bool(objs) and rng.uniform() < STACK_PROBABILITY
        cls_tries += 1
        o = _place_object(rng, cls_name, h, w, s, objs, covers, stack and cls_tries <= 10)
        if o is None:
            continue
        ok = True
        if stack and cls_tries <= 10 and not any(np.any(p.mask & o.mask) for p in objs):
            continue
        for i, p in enumerate(objs):
            inter = int(np.count_nonzero(p.mask & o.mask))
            if 0 < inter < max(40 * s * s, 0.04 * min(p.area, o.area)):
                ok = False  # an ambiguous sliver of contact
                break
            new_cover = covers[i] | o.mask
            if inter > 0:
                visible = np.count_nonzero(p.mask & ~new_cover)
                if visible < MIN_VISIBLE_FRACTION * p.area:
                    ok = False
                    break
            if _grasp_ok(p, new_cover).sum() < MIN_GRASPS:
                ok = False
                break
        if not ok:
            continue
        for cov in covers:
            cov |= o.mask
        objs.append(o)
        cls_name = None
        covers.append(np.zeros((h, w), bool))
    n = len(objs)
    rel = np.full((n, n), NONE, np.int32)
    for i in range(n):
        objs[i].grasps = objs[i].grasps[_grasp_ok(objs[i], covers[i])]
        for k in range(i + 1, n):
            if np.any(objs[i].mask & objs[k].mask):
                rel[i, k] = PARENT
                rel[k, i] = CHILD
    return objs, rel
