"""Raw network outputs for given boxes, for anyone comparing or porting weights.

    python -m mtgrasp_jax.inspect --ckpt WORKDIR --image IMG --boxes BOXES.npy \
        [--pairs PAIRS.npy] --out OUT.npz

``BOXES.npy``: (N, 4) x1y1x2y2, 0-based continuous pixels of IMG, 1 <= N <= 300. ``PAIRS.npy``:
(P, 2) int, ordered pairs (i, j) of box indices, i != j, P <= 2000 (default: every ordered pair,
i != j, row-major; one box has none). IMG is resized and padded into the canvas as at test time
(``data.augment.resize_and_pad``); an image that already has the canvas size is not resized, so
its pixels are the canvas's. IMG must be at least 16 x 16 pixels (one cell of the stride-16
features).

Box rule: every box has x1 < x2 and y1 < y2 and overlaps the image (x1 < W, x2 > 0, y1 < H,
y2 > 0 for a W x H image), and no coordinate lies more than one image size beyond the image
(-W <= x1, x2 <= 2 W, and likewise in y); other boxes are refused. A box that extends past the
image's edge is used as given, not clipped (another implementation given the same boxes pools
the same region): the RoI pooling then reads the canvas's zero padding beyond the image and,
beyond the canvas, what its op gives outside the feature map.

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
* ``relation_logits`` (P, 3) of the ordered pairs: 0 parent (j lies on i), 1 child, 2 none
  ((0, 3) when there is no pair);
* ``boxes_canvas`` (N, 4), ``scale``: the boxes as the network saw them.

Exit status 0, or 2 with one line on stderr. Every argument is checked (the workdir and step,
the image, the boxes and pairs against the rules above, ``--out``) before the checkpoint is
read, and nothing is written until the outputs are computed (``--out`` atomically). A
checkpoint whose BatchNorm statistics are negative or not finite is refused
(``workdir.restore_workdir``).
"""

from __future__ import annotations

import sys

import numpy as np


def inspect_outputs(predictor, image: np.ndarray, boxes: np.ndarray,
                    pairs: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The outputs of the module docstring for an ``inference.Predictor``, an (H, W, 3) uint8
    RGB image, boxes (N, 4) image pixels and pairs (P, 2), P >= 0 (None: all ordered pairs).
    The inputs are not checked here (``main`` checks them: :func:`check_arguments`)."""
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
        if len(first):
            rel = m.pair_logits(feats, bx, first, second, images)
        else:   # one box, or an empty --pairs: no relation to compute
            rel = jnp.zeros((1, 0, 3), jnp.float32)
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


MAX_BOXES = 300          # the RoIs of one test image in configs/vmrd.py
MAX_PAIRS = 2000
MIN_IMAGE_SIDE = 16      # one cell of the stride-16 C4 features


class InputError(ValueError):
    """A bad argument (one line naming the flag)."""


def _load_array(path, flag: str, what: str, width: int, kinds: str) -> np.ndarray:
    """The (rows, ``width``) array of the .npy ``path`` with a dtype kind in ``kinds``;
    InputError (one line naming ``flag``, the file and what it really is) otherwise."""
    import os

    from mtgrasp_jax.weights.convert import file_kind

    where = f"{flag} {path}"
    if os.path.isdir(path):
        raise InputError(f"{where}: is a folder, not a .npy file")
    if not os.path.isfile(path):
        raise InputError(f"{where}: no such file")
    kind = file_kind(path)
    if kind != "a .npy array":
        raise InputError(f"{where}: {kind}, not a .npy array (numpy.save writes one)")
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as e:
        if "pickle" in str(e):
            raise InputError(f"{where}: a .npy of Python objects (dtype object), not of "
                             "numbers") from None
        raise InputError(f"{where}: a damaged .npy ({str(e).splitlines()[0]})") from None
    except (OSError, EOFError) as e:
        raise InputError(f"{where}: a truncated or damaged .npy ({e})") from None
    rows = "N" if width == 4 else "P"
    numbers = "integers" if kinds == "iu" else "numbers"
    if a.ndim != 2 or a.shape[1] != width or a.dtype.kind not in kinds:
        raise InputError(f"{where}: {what} must be an ({rows}, {width}) array of {numbers}, got "
                         f"shape {a.shape} dtype {a.dtype}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise InputError(f"{where}: {what} holds non-finite values")
    return a


def box_problem(boxes: np.ndarray, height: int, width: int) -> str | None:
    """Why ``boxes`` (N, 4) x1y1x2y2 break the box rule of the module docstring for a
    ``width`` x ``height`` image (naming the first bad box), or None."""
    b = np.asarray(boxes, np.float64)
    x1, y1, x2, y2 = b.T
    checks = (
        ((x2 <= x1) | (y2 <= y1), "has x2 <= x1 or y2 <= y1 (no area); boxes are x1, y1, x2, "
                                  "y2 with x1 < x2 and y1 < y2"),
        ((x1 >= width) | (x2 <= 0) | (y1 >= height) | (y2 <= 0),
         f"lies outside the {width} x {height} image"),
        ((x1 < -width) | (x2 > 2 * width) | (y1 < -height) | (y2 > 2 * height),
         f"reaches more than one image size beyond the {width} x {height} image (x in "
         f"[{-width}, {2 * width}], y in [{-height}, {2 * height}])"),
    )
    for bad, why in checks:
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            more = int(bad.sum()) - 1
            box = ", ".join(f"{v:g}" for v in b[i])
            return (f"box {i} ({box}) {why}" + (f"; so do {more} more" if more else ""))
    return None


def check_arguments(a) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Every check of the command line that needs no checkpoint -> (image, boxes, pairs);
    InputError (one line) for the first bad argument. Reads, writes nothing."""
    import os

    from mtgrasp_jax.data.jpeg import decode_rgb
    from mtgrasp_jax.export import workdir_problem
    from mtgrasp_jax.weights.cli import out_file_problem

    if (problem := workdir_problem(a.ckpt, a.step)) is not None:
        raise InputError(problem)
    if os.path.isdir(a.image):
        raise InputError(f"--image {a.image}: is a folder, not an image file")
    if not os.path.isfile(a.image):
        raise InputError(f"--image {a.image}: no such file")
    try:
        image = decode_rgb(a.image)
    except ValueError as e:
        raise InputError(f"--image {e}") from None
    h, w = image.shape[:2]
    if min(h, w) < MIN_IMAGE_SIDE:
        raise InputError(f"--image {a.image}: a {w} x {h} image; the network needs at least "
                         f"{MIN_IMAGE_SIDE} x {MIN_IMAGE_SIDE} pixels (one cell of its stride-16 "
                         "features)")
    boxes = _load_array(a.boxes, "--boxes", "boxes", 4, "fiu")
    n = len(boxes)
    if not 1 <= n <= MAX_BOXES:
        raise InputError(f"--boxes {a.boxes}: {n} boxes; give 1 to {MAX_BOXES}")
    if (problem := box_problem(boxes, h, w)) is not None:
        raise InputError(f"--boxes {a.boxes}: {problem}")
    pairs = None
    if a.pairs is not None:
        pairs = _load_array(a.pairs, "--pairs", "pairs", 2, "iu")
        if len(pairs) > MAX_PAIRS:
            raise InputError(f"--pairs {a.pairs}: {len(pairs)} pairs; give at most {MAX_PAIRS}")
        if len(pairs) and (pairs.min() < 0 or pairs.max() >= n
                           or np.any(pairs[:, 0] == pairs[:, 1])):
            raise InputError(f"--pairs {a.pairs}: pairs must be (i, j), i != j, indices of the "
                             f"{n} boxes")
    elif n * (n - 1) > MAX_PAIRS:
        raise InputError(f"--boxes {a.boxes}: {n} boxes make {n * (n - 1)} ordered pairs, more "
                         f"than {MAX_PAIRS}; choose the pairs with --pairs")
    if (problem := out_file_problem(a.out)) is not None:
        raise InputError(problem)
    inputs = {"--image": a.image, "--boxes": a.boxes, "--pairs": a.pairs}
    for flag, path in inputs.items():
        if path is not None and os.path.abspath(path) == os.path.abspath(a.out):
            raise InputError(f"--out {a.out}: is the {flag} file; name another output")
    return image, boxes, pairs


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m mtgrasp_jax.inspect", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Raw outputs of a trained network on given boxes.", epilog=__doc__)
    ap.add_argument("--ckpt", required=True, help="a training workdir")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    ap.add_argument("--image", required=True,
                    help=f"an RGB image file, at least {MIN_IMAGE_SIDE} x {MIN_IMAGE_SIDE}")
    ap.add_argument("--boxes", required=True,
                    help=f"(N, 4) .npy, x1y1x2y2 image pixels, 1 <= N <= {MAX_BOXES}; see the "
                         "box rule below (a box past the image's edge is used as given, not "
                         "clipped)")
    ap.add_argument("--pairs", default=None,
                    help=f"(P, 2) int .npy of ordered box pairs (i, j), P <= {MAX_PAIRS} "
                         "(default: every ordered pair)")
    ap.add_argument("--out", required=True, help="output .npz (written atomically)")
    a = ap.parse_args(argv)
    try:
        image, boxes, pairs = check_arguments(a)
        from mtgrasp_jax.atomic import atomic_path
        from mtgrasp_jax.inference import Predictor

        predictor = Predictor.from_workdir(a.ckpt, a.step)
        out = inspect_outputs(predictor, image, boxes, pairs)
        with atomic_path(a.out) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **out)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        if "mtgrasp_jax.train_state.checkpoint" in sys.modules:   # a restore was under way
            sys.modules["mtgrasp_jax.train_state.checkpoint"].quiet_third_party_errors()
        return 2
    print(f"wrote {a.out}: " + ", ".join(f"{k} {v.shape}" for k, v in out.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
