"""The synthetic scenes' pictures: a textured table, textured objects, shadows and noise.

Part of the generator of ``data/synthetic.py``. Every random draw comes from the
``np.random.Generator`` passed in, in a fixed order: changing the order of the draws changes
every generated picture.
"""

from __future__ import annotations

import cv2
import numpy as np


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


def render(rng, h, w, s, objs):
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
