"""Raw network outputs for given boxes, for anyone comparing or porting weights.

    python -m mtgrasp_jax.inspect --ckpt WORKDIR --image IMG --boxes BOXES.npy \
        [--pairs PAIRS.npy] --out OUT.npz

``BOXES.npy``: (N, 4) x1y1x2y2, 0-based continuous pixels of IMG. ``PAIRS.npy``: (P, 2) int,
ordered pairs (i, j) of box indices (default: every ordered pair, i != j, row-major). IMG is
resized and padded into the canvas as at test time (``data.augment.resize_and_pad``); an
image that already has the canvas size is not resized, so its pixels are the canvas's.

``OUT.npz`` holds, in the project's conventions (``docs/conventions.md``), float32:

* ``c4`` (1, h, w, C): the backbone's C4 features (stride 16) of the canvas;
* ``rpn_objectness`` (h*w*A,): foreground probabilities (sigmoid), anchors in (y, x, a) order,
  a = ratio index * len(scales) + scale index (``ops.anchors.rpn_anchors``);
  ``rpn_deltas`` (h*w*A, 4): (dx, dy, dw, dh) on those anchors;
* ``cls_logits`` (N, classes), column 0 background; ``box_deltas`` (N, 4 * classes), the
  deltas of class c at ``4 c .. 4 c + 3``, normalised by ``roi.box_stds``; both from the
  object head on the given boxes (scaled to the canvas);
* ``grasp_deltas`` (N, g, g, k, 5) and ``grasp_logits`` (N, g, g, k, 2) of the grasp head on
  each box: cell (iy, ix), oriented anchor a at angle ``-90 + 180 (a + 0.5) / k`` degrees
  (clockwise on screen, the project's sign), deltas (dx, dy, dw, dh, dtheta) of Eq. 1 divided by
  ``grasp.std``, logits (not graspable, graspable);
* ``relation_logits`` (P, 3) of the ordered pairs: 0 parent (j lies on i), 1 child, 2 none;
* ``boxes_canvas`` (N, 4), ``scale``: the boxes as the network saw them.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def inspect_outputs(predictor, image: np.ndarray, boxes: np.ndarray,
                    pairs: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The outputs of the module docstring for an ``inference.Predictor``, an (H, W, 3) uint8
    RGB image, boxes (N, 4) image pixels and pairs (P, 2) (None: all ordered pairs)."""
    import jax
    import jax.numpy as jnp

    from mtgrasp_jax.reasoning.relation import ordered_pairs

    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    n = len(boxes)
    if pairs is None:
        first, second = ordered_pairs(n)
    else:
        pairs = np.asarray(pairs).reshape(-1, 2)
        first, second = pairs[:, 0].astype(np.int32), pairs[:, 1].astype(np.int32)
    canvas, size, scale = predictor.prepare(image)
    cb = boxes * np.float32(scale)

    def outputs(m, images, bx):
        feats = m.extract(images)
        rpn_logits, rpn_deltas = m.rpn(feats)
        pooled, cls_logits, box_deltas = m.object_outputs(feats, bx)
        g_deltas, g_logits = m.grasp_outputs(pooled)
        rel = m.pair_logits(feats, bx, first, second, images)
        return dict(c4=feats.astype(jnp.float32), rpn_objectness=jax.nn.sigmoid(rpn_logits)[0],
                    rpn_deltas=rpn_deltas[0], cls_logits=cls_logits[0],
                    box_deltas=box_deltas[0].reshape(n, -1), grasp_deltas=g_deltas[0],
                    grasp_logits=g_logits[0], relation_logits=rel[0])

    out = jax.device_get(jax.jit(lambda v, x, b: predictor.model.apply(
        v, x, b, method=outputs))(predictor.variables, canvas[None], cb[None]))
    g, k = int(predictor.config.model.roi.pool_size), int(predictor.config.model.grasp.k)
    out["grasp_deltas"] = out["grasp_deltas"].reshape(n, g, g, k, 5)
    out["grasp_logits"] = out["grasp_logits"].reshape(n, g, g, k, 2)
    out = {key: np.asarray(v, np.float32) for key, v in out.items()}
    out["boxes_canvas"] = cb
    out["scale"] = np.float32(scale)
    return out


def _load_array(path, what, shape_tail, kind):
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a .npy array ({e})") from None
    if a.ndim != 2 or a.shape[1] != shape_tail or a.dtype.kind not in kind:
        raise ValueError(f"{path}: {what} must be an ({'N' if shape_tail == 4 else 'P'}, "
                         f"{shape_tail}) array, got shape {a.shape} dtype {a.dtype}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: {what} holds non-finite values")
    return a


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mtgrasp_jax.inspect",
                                 description="Raw outputs of a trained network on given boxes "
                                             "(see the module docstring for the layout).")
    ap.add_argument("--ckpt", required=True, help="a training workdir")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    ap.add_argument("--image", required=True, help="an RGB image file")
    ap.add_argument("--boxes", required=True, help="(N, 4) .npy, x1y1x2y2 image pixels")
    ap.add_argument("--pairs", default=None, help="(P, 2) .npy of ordered box pairs (i, j)")
    ap.add_argument("--out", required=True, help="output .npz")
    a = ap.parse_args(argv)
    try:
        from mtgrasp_jax.atomic import atomic_path
        from mtgrasp_jax.inference import Predictor, load_image

        boxes = _load_array(a.boxes, "boxes", 4, "fiu")
        if len(boxes) < 1:
            raise ValueError(f"{a.boxes}: no boxes")
        pairs = None if a.pairs is None else _load_array(a.pairs, "pairs", 2, "iu")
        if pairs is not None and (pairs.min(initial=0) < 0 or pairs.max(initial=0) >= len(boxes)
                                  or np.any(pairs[:, 0] == pairs[:, 1])):
            raise ValueError(f"{a.pairs}: pairs must be (i, j), i != j, indices of the "
                             f"{len(boxes)} boxes")
        image = load_image(a.image)
        predictor = Predictor.from_workdir(a.ckpt, a.step)
        out = inspect_outputs(predictor, image, boxes, pairs)
        with atomic_path(a.out) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **out)
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {a.out}: " + ", ".join(f"{k} {v.shape}" for k, v in out.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
