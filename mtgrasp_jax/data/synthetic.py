"""Built-in synthetic table-top stacking scenes, written to disk in the VMRD layout.

The scenes are a stand-in for VMRD that needs no download: a seeded, deterministic generator
draws 2-5 (up to 9) flat coloured shapes on a textured table, many of them overlapping, and writes

```
<root>/Annotations/<id>.xml        VOC: <name>, <bndbox> (1-based), <index>, <father>, <children>
<root>/JPEGImages/<id>.jpg
<root>/Grasps/<id>.txt             x1 y1 x2 y2 x3 y3 x4 y4 node_id class_name
<root>/Masks/<id>.png              16-bit PNG: bit k set where the k-th <object> of the XML lies
<root>/ImageSets/Main/trainval.txt and test.txt
<root>/manifest.json               the generator parameters (reuse / regenerate decision)
```

which ``data/vmrd.py`` reads back exactly like real VMRD (DESIGN promise 5). ``Masks/`` is the
one extra (real VMRD has no masks): each object's full pixel mask, occluded parts included, for
the mask supervision of ``model.mask`` (``data.object_masks``); the visible
part of an object follows from the masks and the stacking (``targets.object_mask_targets``).

Ground truth, by construction:

* **Stacking.** Objects are drawn in order; an object drawn later lies on top of every earlier
  object whose (full) mask it overlaps. So object ``i`` is the PARENT of object ``k`` when
  ``i`` was drawn before ``k`` and their pixel masks overlap (mask overlap, not box overlap).
  Placements that would create an ambiguous sliver of overlap (a few pixels) are rejected, so
  every pair either clearly overlaps or does not touch. The relation graph is acyclic (edges go
  from earlier to later objects). Both ``<father>`` and ``<children>`` are written.
* **Boxes** are the full (amodal) extent of each object's mask, occluded parts included, as
  VMRD's annotators box whole objects; 0-based continuous ``(x1, y1, x2, y2)`` =
  ``(min col, min row, max col + 1, max row + 1)``, written 1-based (+1) in the XML.
  An object must keep at least ``MIN_VISIBLE_FRACTION`` of its mask visible.
* **Grasps** are rectangles across the object's narrow dimension (the opening edge p1 -> p2
  spans the object plus a margin, the jaws p2 -> p3 and p4 -> p1 lie just outside it), generated
  from per-shape candidate centres and angles, fitted to the object's mask, and kept only if
  the jaws do not land on the object itself, the rectangle lies inside the image and at most
  ``MAX_GRASP_COVER`` of it is covered by objects on top. Each object keeps at least
  ``MIN_GRASPS``; a placement that would leave an earlier object with fewer is rejected.
* **Node ids** (``<index>``) are distinct random integers, and objects appear in the XML in a
  shuffled order, so the reader's node-id handling is exercised.

Determinism: image ``i`` of split ``s`` is generated from ``SeedSequence([seed, s, i])`` alone,
so the files do not depend on the number of worker processes.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from mtgrasp_jax.geometry.grasps import normalize_angle, rect_to_corners
from mtgrasp_jax.labels import BACKGROUND

SYNTHETIC_CLASSES: tuple[str, ...] = (
    BACKGROUND, "bar", "disc", "ring", "triangle", "cross", "l_shape", "ellipse", "star",
)

GENERATOR_VERSION = 2          # 2: Masks/ (the images and labels are those of version 1)
MANIFEST = "manifest.json"
MIN_VISIBLE_FRACTION = 0.5   # of an object's mask that must stay visible
MAX_GRASP_COVER = 0.2        # of a grasp rectangle that objects on top may cover
MIN_GRASPS = 2               # per object
STACK_PROBABILITY = 0.6      # share of placements aimed at an earlier object
_SPLITS = (("trainval", 0), ("test", 1))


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


class _Obj:
    __slots__ = ("cls", "mask", "area", "bbox", "grasps", "samples", "colour", "texture")


def _place_object(rng, cls_name, h, w, s, objs, covers, stack):
    """Try to place one object (near a visible part of an earlier one if ``stack``).

    Returns an _Obj (not yet committed) or None.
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
    o = _Obj()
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


def _layout(rng, h, w, n_target, s):
    """Place up to n_target objects. Returns (objects, relations (N, N) PARENT/CHILD/NONE)."""
    from mtgrasp_jax.labels import CHILD, NONE, PARENT

    names = SYNTHETIC_CLASSES[1:]
    objs: list[_Obj] = []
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


# ----------------------------------------------------------------------------------------------
# Rendering.


def _smooth_noise(rng, h, w, cells, amp):
    small = rng.normal(0, 1, (cells, cells)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) * amp


def _hsv_to_rgb(hh, ss, vv):
    px = np.array([[[hh * 360.0, ss, vv]]], np.float32)
    return cv2.cvtColor(px, cv2.COLOR_HSV2RGB)[0, 0] * 255.0


def _background(rng, h, w, s):
    base = _hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0.05, 0.35), rng.uniform(0.45, 0.85))
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    img += _smooth_noise(rng, h, w, int(rng.integers(3, 8)), rng.uniform(6, 16))[..., None]
    kind = rng.integers(3)
    if kind == 0:  # wood-like grain
        yy = np.arange(h, dtype=np.float32)[:, None]
        xx = np.arange(w, dtype=np.float32)[None, :]
        a = rng.uniform(0, np.pi)
        period = rng.uniform(6, 20) * s
        warp = _smooth_noise(rng, h, w, 4, 8 * s)
        g = np.sin((xx * np.cos(a) + yy * np.sin(a) + warp) * 2 * np.pi / period)
        img += (g * rng.uniform(4, 10))[..., None]
    elif kind == 1:  # tiles
        period = int(rng.uniform(30, 70) * s)
        yy, xx = np.mgrid[0:h, 0:w]
        lines = ((xx % period) < 2) | ((yy % period) < 2)
        img[lines] *= 0.8
    img += rng.standard_normal((h, w, 1), dtype=np.float32) * np.float32(3.0)
    return img


def _object_appearance(rng, bbox, s):
    """An RGB texture (bh, bw, 3) float32 for the object's bbox."""
    x1, y1, x2, y2 = (int(v) for v in bbox)
    bh, bw = y2 - y1, x2 - x1
    hue = rng.uniform(0, 1)
    c1 = _hsv_to_rgb(hue, rng.uniform(0.45, 1.0), rng.uniform(0.4, 0.95))
    c2 = _hsv_to_rgb((hue + rng.uniform(0.08, 0.5)) % 1, rng.uniform(0.3, 1.0),
                     rng.uniform(0.3, 0.95))
    yy, xx = np.mgrid[0:bh, 0:bw].astype(np.float32)
    kind = int(rng.integers(5))
    if kind == 0:      # solid
        t = np.zeros((bh, bw), np.float32)
    elif kind == 1:    # stripes
        a = rng.uniform(0, np.pi)
        period = rng.uniform(6, 16) * s
        t = (np.sin((xx * np.cos(a) + yy * np.sin(a)) * 2 * np.pi / period) > 0.3)
        t = t.astype(np.float32)
    elif kind == 2:    # checker
        p = max(int(rng.uniform(6, 14) * s), 2)
        t = (((xx // p) + (yy // p)) % 2).astype(np.float32)
    elif kind == 3:    # dots
        p = rng.uniform(8, 16) * s
        t = ((np.mod(xx, p) - p / 2) ** 2 + (np.mod(yy, p) - p / 2) ** 2
             < (0.28 * p) ** 2).astype(np.float32)
    else:              # blotchy
        t = (_smooth_noise(rng, bh, bw, 5, 1.0) > 0.3).astype(np.float32)
    tex = c1[None, None, :] * (1 - t[..., None]) + c2[None, None, :] * t[..., None]
    # Shading: a gentle linear light gradient over the object.
    a = rng.uniform(0, 2 * np.pi)
    g = ((xx - bw / 2) * np.cos(a) + (yy - bh / 2) * np.sin(a)) / max(bw, bh, 1)
    tex *= (1.0 + 0.25 * g)[..., None]
    return tex


def _render(rng, h, w, s, objs):
    img = _background(rng, h, w, s)
    dx, dy = int(round(3 * s)) + 1, int(round(4 * s)) + 1
    sigma = 2.0 * s + 0.5
    pad = dx + dy + int(3 * sigma) + 2
    kernel = np.ones((3, 3), np.uint8)
    for o in objs:
        x1, y1, x2, y2 = (int(v) for v in o.bbox)
        # Work in a window around the object: a soft drop shadow on everything below, the
        # textured object, and a darker rim so that stacked objects of similar colour stay
        # distinct.
        wx1, wy1 = max(x1 - pad, 0), max(y1 - pad, 0)
        wx2, wy2 = min(x2 + pad, w), min(y2 + pad, h)
        win = img[wy1:wy2, wx1:wx2]
        m8 = o.mask[wy1:wy2, wx1:wx2].astype(np.uint8)
        sh = np.zeros(m8.shape, np.float32)
        sh[dy:, dx:] = m8[:-dy, :-dx]
        sh = cv2.GaussianBlur(sh, (0, 0), sigma)
        win *= (1.0 - 0.35 * sh)[..., None]
        tex = _object_appearance(rng, o.bbox, s)
        crop = img[y1:y2, x1:x2]
        mk = o.mask[y1:y2, x1:x2]
        crop[mk] = tex[mk]
        edge = (m8 - cv2.erode(m8, kernel, borderValue=0)).astype(bool)
        win[edge] *= 0.6
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(rng.uniform(1.5, 5.0))
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    return np.clip(img, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# One image -> files.


def _xml(image_id, h, w, objs, node_ids, rel, order):
    from mtgrasp_jax.labels import CHILD, PARENT

    lines = ["<annotation>", "  <folder>synthetic</folder>",
             f"  <filename>{image_id}.jpg</filename>",
             f"  <size><width>{w}</width><height>{h}</height><depth>3</depth></size>"]
    for i in order:
        o = objs[i]
        x1, y1, x2, y2 = o.bbox
        fathers = [node_ids[j] for j in range(len(objs)) if rel[i, j] == CHILD]
        children = [node_ids[j] for j in range(len(objs)) if rel[i, j] == PARENT]
        lines += [
            "  <object>",
            f"    <name>{o.cls}</name>",
            "    <pose>Unspecified</pose>",
            "    <truncated>0</truncated>",
            "    <difficult>0</difficult>",
            "    <bndbox>"
            f"<xmin>{int(x1) + 1}</xmin><ymin>{int(y1) + 1}</ymin>"
            f"<xmax>{int(x2) + 1}</xmax><ymax>{int(y2) + 1}</ymax></bndbox>",
            f"    <index>{node_ids[i]}</index>",
            "    <father>" + "".join(f"<num>{v}</num>" for v in fathers) + "</father>",
            "    <children>" + "".join(f"<num>{v}</num>" for v in children) + "</children>",
            "  </object>",
        ]
    lines.append("</annotation>")
    return "\n".join(lines) + "\n"


def generate_scene(seed_seq, image_size, min_objects, max_objects):
    """One scene in memory: (image (H, W, 3) uint8 RGB, objects, relations (N, N), node_ids)."""
    rng = np.random.default_rng(seed_seq)
    h, w = image_size
    s = min(h, w) / 320.0
    for _ in range(50):
        n = int(rng.integers(min_objects, max_objects + 1))
        objs, rel = _layout(rng, h, w, n, s)
        if len(objs) >= min_objects:
            break
    else:
        raise RuntimeError(f"could not place {min_objects} objects on a {h}x{w} image")
    n = len(objs)
    node_ids = [int(v) for v in rng.choice(np.arange(1, 3 * n + 3), size=n, replace=False)]
    image = _render(rng, h, w, s, objs)
    return image, objs, rel, node_ids


def _write_one(args):
    root, image_id, seed, split_code, index, image_size, min_objects, max_objects = args
    ss = np.random.SeedSequence([seed, split_code, index])
    image, objs, rel, node_ids = generate_scene(ss, image_size, min_objects, max_objects)
    h, w = image_size
    rng = np.random.default_rng(ss.spawn(1)[0])
    order = rng.permutation(len(objs))
    root = Path(root)
    ok = cv2.imwrite(str(root / "JPEGImages" / f"{image_id}.jpg"), image[:, :, ::-1],
                     [cv2.IMWRITE_JPEG_QUALITY, 92])
    if not ok:
        raise OSError(f"could not write {root / 'JPEGImages' / image_id}.jpg")
    (root / "Annotations" / f"{image_id}.xml").write_text(
        _xml(image_id, h, w, objs, node_ids, rel, order))
    lines = []
    for i in order:
        o = objs[i]
        for g in o.grasps:
            c = rect_to_corners(g).reshape(-1)
            lines.append(" ".join(f"{v:.1f}" for v in c) + f" {node_ids[i]} {o.cls}")
    (root / "Grasps" / f"{image_id}.txt").write_text("\n".join(lines) + "\n")
    write_object_masks(root / "Masks" / f"{image_id}.png", [objs[i].mask for i in order])
    return len(objs)


def write_object_masks(path, masks) -> None:
    """Write full object masks as one 16-bit PNG: bit k of a pixel is set where ``masks[k]``
    ((H, W) bool, in the order of the XML's objects) is; at most 16 objects."""
    if len(masks) > 16:
        raise ValueError(f"{path}: {len(masks)} objects; a 16-bit mask file holds at most 16")
    packed = np.zeros(masks[0].shape, np.uint16)
    for k, m in enumerate(masks):
        packed |= (np.asarray(m, bool).astype(np.uint16) << np.uint16(k))
    if not cv2.imwrite(str(path), packed):
        raise OSError(f"could not write {path}")


# ----------------------------------------------------------------------------------------------
# The dataset on disk.


def _params(num_train, num_test, image_size, min_objects, max_objects, seed):
    return {
        "generator": "mtgrasp_jax.data.synthetic",
        "version": GENERATOR_VERSION,
        "num_train": int(num_train),
        "num_test": int(num_test),
        "image_size": [int(image_size[0]), int(image_size[1])],
        "min_objects": int(min_objects),
        "max_objects": int(max_objects),
        "seed": int(seed),
        "classes": list(SYNTHETIC_CLASSES),
    }


def read_manifest(root) -> dict | None:
    """The generator parameters stored in ``root``, or None if there are none."""
    p = Path(root) / MANIFEST
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def ensure_dataset(root, num_train=3000, num_test=300, image_size=(320, 320), min_objects=2,
                   max_objects=5, seed=0, workers=None) -> Path:
    """Generate the synthetic dataset into ``root`` unless it is already there.

    Args:
      root: target directory (VMRD layout, see the module docstring).
      num_train, num_test: images in ``trainval`` and ``test``.
      image_size: ``(H, W)`` pixels; object sizes scale with ``min(H, W) / 320`` (about
        50-150 px on a 320 px image, so detectable at stride 16).
      min_objects, max_objects: objects per image, drawn uniformly (max at most 9); the
        generator may place fewer than drawn (never fewer than ``min_objects``) when the table
        is full.
      seed: the dataset seed; image ``i`` of a split depends only on ``(seed, split, i)``.
      workers: processes (None: all CPUs, 1 for small sets; 1: in this process).
    Returns:
      ``Path(root)``.

    A ``manifest.json`` with the parameters marks a finished dataset: a second call with the
    same parameters returns at once; different parameters regenerate it (only if ``root`` holds
    a manifest written by this generator; any other non-empty ``root`` is an error). Generation
    goes to a temporary sibling directory which is renamed into place at the end, so ``root``
    is never half-written. Progress goes to stderr.
    """
    if not 1 <= min_objects <= max_objects <= 9:
        raise ValueError(f"need 1 <= min_objects <= max_objects <= 9, got "
                         f"{min_objects}, {max_objects}")
    root = Path(root)
    params = _params(num_train, num_test, image_size, min_objects, max_objects, seed)
    old = read_manifest(root)
    if old == params:
        return root
    if root.exists() and any(root.iterdir()):
        if old is None or old.get("generator") != params["generator"]:
            raise FileExistsError(
                f"{root}: exists and is not a synthetic dataset written by this generator "
                f"(no {MANIFEST}); refusing to overwrite it")
        print(f"synthetic: parameters changed, regenerating {root}", file=sys.stderr)
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
    try:
        os.chmod(tmp, 0o755)  # mkdtemp makes 0700 directories
        for sub in ("Annotations", "JPEGImages", "Grasps", "Masks", "ImageSets/Main"):
            (tmp / sub).mkdir(parents=True, exist_ok=True)
        jobs, split_ids = [], {}
        start = 0
        for (split, code), count in zip(_SPLITS, (num_train, num_test), strict=True):
            ids = [f"{start + i:06d}" for i in range(count)]
            split_ids[split] = ids
            jobs += [(str(tmp), image_id, seed, code, i, tuple(image_size), min_objects,
                      max_objects) for i, image_id in enumerate(ids)]
            start += count
        total = len(jobs)
        if workers is None:
            workers = 1 if total < 64 else min(os.cpu_count() or 1, 8)
        t0 = time.time()
        print(f"synthetic: generating {total} images {image_size[0]}x{image_size[1]} into "
              f"{root} ({workers} worker(s))", file=sys.stderr)
        step = max(total // 10, 50)

        def progress(done):
            if done % step == 0 or done == total:
                el = time.time() - t0
                print(f"synthetic: {done}/{total} images, {el:.1f} s", file=sys.stderr)

        if workers <= 1:
            for k, job in enumerate(jobs, 1):
                _write_one(job)
                progress(k)
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=ctx) as ex:
                for k, _ in enumerate(ex.map(_write_one, jobs, chunksize=16), 1):
                    progress(k)
        for split, ids in split_ids.items():
            (tmp / "ImageSets" / "Main" / f"{split}.txt").write_text(
                "".join(f"{i}\n" for i in ids))
        (tmp / MANIFEST).write_text(json.dumps(params, indent=1) + "\n")
        if read_manifest(root) == params:  # someone else finished first
            shutil.rmtree(tmp)
            return root
        if root.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{root.name}.old-", dir=root.parent))
            os.replace(root, trash / "data")
            os.replace(tmp, root)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(f"synthetic: done in {time.time() - t0:.1f} s", file=sys.stderr)
    return root
