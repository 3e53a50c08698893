"""Plan a grasp on one image with a trained model: detections, relationship tree, the plan.

    python demo.py --ckpt runs/synthetic --image cache/synthetic_default/JPEGImages/003000.jpg \
        --target disc [--depth depth.npy --intrinsics fx,fy,cx,cy] [--out demo.png]

Prints the detections (score > --score), the manipulation relationship tree, what to grasp next
for the target (and the whole predicted order) and writes the picture of the plan
(``mtgrasp_jax/plan_picture.py``: the detections, the target framed, the object to take now with
its grasp, the order numbered on the boxes, the tree and the plan in words): --out PATH, by
default <image stem>_plan.png in the working directory (never beside the image, which may be a
dataset's JPEGImages/). With --depth
(an .npy of float metres, or a 16-bit PNG of millimetres, of the RGB image's size) and
--intrinsics it also turns the grasp into a robot grasp (position, approach, closing direction,
width) in the camera frame, or in the robot frame with --calibration (a JSON {"image_points":
[[u, v], ...], "depths": [...], "robot_points": [[x, y, z], ...]} of >= 4 non-coplanar
reference points). A depth image of another size needs its own intrinsics (--depth-intrinsics;
same viewpoint).

Every mistake in the input is one line "error: ..." on stderr naming the file or option, and
exit code 2; the arguments are checked before the checkpoint is loaded. Exit code 1: no robot
grasp could be planned on this image (e.g. no surface normal around the grasp point).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

# a depth .npy whose median valid value exceeds this many metres is taken for millimetres
MAX_MEDIAN_DEPTH_M = 20.0


class InputError(Exception):
    """A mistake in demo.py's input: one sentence naming the file or option."""


def _read_depth(path: str) -> np.ndarray:
    """The --depth file as (H, W) float64 metres; InputError for anything else."""
    from mtgrasp_jax.runtime.depth import check_depth, valid_depth

    where = f"--depth {path}"
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{where}: no such file")
    if p.suffix.lower() == ".npy":
        try:
            d = np.load(p, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise InputError(f"{where}: not a readable .npy file ({e})") from None
        if not isinstance(d, np.ndarray):
            raise InputError(f"{where}: not a single .npy array (an .npz archive?)")
        if d.dtype.kind == "b":
            raise InputError(f"{where}: holds a bool array (a mask?), not depth in metres")
        if d.dtype.kind in "iu":
            raise InputError(f"{where}: holds integers ({d.dtype}) of unknown unit; an .npy "
                             "depth must be float metres (for millimetres save depth / 1000.0)")
        if d.dtype.kind != "f":
            raise InputError(f"{where}: holds {d.dtype} values, not float metres")
        scale = 1.0
    else:
        import cv2

        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise InputError(f"{where}: not a readable image (give an .npy of float metres or a "
                             "16-bit PNG of millimetres)")
        if d.ndim == 3 and d.shape[2] == 1:
            d = d[:, :, 0]
        if d.ndim != 2:
            raise InputError(f"{where}: a {d.shape[2]}-channel image, not a one-channel depth "
                             "image (16-bit millimetres)")
        if d.dtype != np.uint16:
            raise InputError(f"{where}: {d.dtype} pixels; a depth image file must be 16-bit "
                             "unsigned (uint16) millimetres (an 8-bit image holds no metric "
                             "depth)")
        d = d.astype(np.float64) / 1000.0
        scale = 1e-3
    try:
        d = check_depth(d)
    except ValueError as e:
        raise InputError(f"{where}: {e}") from None
    ok = valid_depth(d)
    if not ok.any():
        raise InputError(f"{where}: no valid depth pixel (all zero, negative or NaN)")
    median = float(np.median(d[ok]))
    if scale == 1.0 and median > MAX_MEDIAN_DEPTH_M:
        raise InputError(f"{where}: median depth {median:.4g} m looks like millimetres, not "
                         "metres (save depth / 1000.0)")
    return d


def _parse_intrinsics(text: str, flag: str):
    from mtgrasp_jax.runtime import CameraIntrinsics

    parts = text.split(",")
    if len(parts) != 4:
        raise InputError(f"{flag} {text!r}: expected four numbers fx,fy,cx,cy, got {len(parts)}")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        raise InputError(f"{flag} {text!r}: fx,fy,cx,cy must be numbers") from None
    try:
        return CameraIntrinsics(*values)
    except ValueError as e:
        raise InputError(f"{flag} {text!r}: {e}") from None


def _numbers(x) -> bool:
    """Whether a parsed JSON value is a number or nested lists of numbers (no bool, no null)."""
    if isinstance(x, list):
        return all(_numbers(v) for v in x)
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _read_calibration(path: str, intrinsics):
    """The camera -> robot transform fitted from the --calibration file; InputError if not."""
    from mtgrasp_jax.runtime import fit_camera_to_robot

    where = f"--calibration {path}"
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{where}: no such file")
    try:
        c = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{where}: not JSON ({e})") from None
    if not isinstance(c, dict):
        raise InputError(f"{where}: expected a JSON object with image_points, depths and "
                         f"robot_points, got {type(c).__name__}")
    arrays = {}
    for key, ndim, width, shape in (("image_points", 2, 2, "[[u, v], ...]"),
                                    ("depths", 1, None, "[z, ...]"),
                                    ("robot_points", 2, 3, "[[x, y, z], ...]")):
        if key not in c:
            raise InputError(f"{where}: no {key!r} field (expected image_points, depths, "
                             "robot_points)")
        if not _numbers(c[key]):
            raise InputError(f"{where}: {key!r} must be {shape} of numbers")
        a = np.asarray(c[key], dtype=np.float64) if c[key] else np.zeros((0,) * ndim)
        if a.ndim != ndim or (width is not None and a.shape[1] != width):
            raise InputError(f"{where}: {key!r} must be {shape}, got an array of shape "
                             f"{a.shape}")
        arrays[key] = a
    counts = {k: len(v) for k, v in arrays.items()}
    if len(set(counts.values())) != 1:
        raise InputError(f"{where}: image_points, depths and robot_points must have one entry per "
                         f"reference point, got {counts['image_points']}, {counts['depths']} and "
                         f"{counts['robot_points']}")
    try:
        return fit_camera_to_robot(arrays["image_points"], arrays["depths"], intrinsics,
                                   arrays["robot_points"])
    except ValueError as e:
        raise InputError(f"{where}: {e}") from None


def _check_out(out: str) -> None:
    """InputError when the picture cannot be written at ``out`` (before any slow work)."""
    import cv2

    p = Path(out)
    ext = p.suffix or ".png"                   # viz.save_image writes PNG without an extension
    if not cv2.haveImageWriter("x" + ext):
        raise InputError(f"--out {out}: OpenCV cannot write {ext} images (use .png or .jpg)")
    if p.is_dir():
        raise InputError(f"--out {out}: is a directory")
    if not p.parent.is_dir():
        raise InputError(f"--out {out}: no directory {p.parent}")


def default_out(image: str) -> str:
    """The picture's path without --out: ``<image stem>_plan.png`` in the working directory."""
    return Path(image).stem + "_plan.png"


def _check_inputs(a) -> dict:
    """Every check that needs no checkpoint: the image, --out, depth, intrinsics, calibration.

    Returns the loaded inputs: ``image``, ``depth``, ``intrinsics``, ``depth_intrinsics``,
    ``transform``, ``frame``. Raises InputError.
    """
    from mtgrasp_jax.data.record import read_rgb  # inference.load_image, without importing JAX

    if not math.isfinite(a.score):
        raise InputError(f"--score {a.score}: must be a finite number")
    if a.depth is None:
        for flag, value in (("--intrinsics", a.intrinsics), ("--depth-intrinsics",
                                                             a.depth_intrinsics),
                            ("--calibration", a.calibration)):
            if value is not None:
                raise InputError(f"{flag} is only used with --depth (the robot grasp)")
    elif a.intrinsics is None:
        raise InputError("--depth needs --intrinsics fx,fy,cx,cy")
    if not (Path(a.ckpt) / "config.json").is_file():
        raise InputError(f"--ckpt {a.ckpt}: not a training workdir (no config.json)")
    if not Path(a.image).is_file():
        raise InputError(f"--image {a.image}: no such file")
    try:
        image = read_rgb(a.image)
    except ValueError as e:
        raise InputError(f"--image {e}") from None
    _check_out(a.out or default_out(a.image))
    got = dict(image=image, depth=None, intrinsics=None, depth_intrinsics=None, transform=None,
               frame=None)
    if a.depth is None:
        return got
    from mtgrasp_jax.runtime import fit_affine

    h, w = image.shape[:2]
    k = _parse_intrinsics(a.intrinsics, "--intrinsics")
    if not (k.cx <= w and k.cy <= h):
        raise InputError(f"--intrinsics {a.intrinsics!r}: the principal point ({k.cx:g}, "
                         f"{k.cy:g}) lies outside the {w}x{h} image {a.image}; intrinsics of "
                         "another resolution?")
    depth = _read_depth(a.depth)
    kd = None
    if a.depth_intrinsics is not None:
        kd = _parse_intrinsics(a.depth_intrinsics, "--depth-intrinsics")
        if not (kd.cx <= depth.shape[1] and kd.cy <= depth.shape[0]):
            raise InputError(
                f"--depth-intrinsics {a.depth_intrinsics!r}: the principal point ({kd.cx:g}, "
                f"{kd.cy:g}) lies outside the {depth.shape[1]}x{depth.shape[0]} depth image "
                f"{a.depth}")
    elif depth.shape != (h, w):
        raise InputError(
            f"--depth {a.depth}: {depth.shape[1]}x{depth.shape[0]} pixels but the image "
            f"{a.image} is {w}x{h}; give a depth image registered pixel for pixel to the RGB "
            "image, or the depth image's own intrinsics with --depth-intrinsics")
    if a.calibration:
        transform, frame = _read_calibration(a.calibration, k), "robot"
    else:
        eye = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
        transform, frame = fit_affine(eye, eye), "camera"
    got.update(depth=depth, intrinsics=k, depth_intrinsics=kd, transform=transform, frame=frame)
    return got


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True, help="training workdir")
    ap.add_argument("--image", required=True, help="RGB image file")
    ap.add_argument("--target", default=None, help="target class name (default: clear the scene)")
    ap.add_argument("--depth", default=None,
                    help="depth registered to the RGB image (.npy float metres or 16-bit PNG mm)")
    ap.add_argument("--intrinsics", default=None,
                    help="fx,fy,cx,cy of the RGB image (and of the depth registered to it)")
    ap.add_argument("--depth-intrinsics", default=None,
                    help="fx,fy,cx,cy of a depth image of another size (same viewpoint)")
    ap.add_argument("--calibration", default=None, help="JSON reference points (see above)")
    ap.add_argument("--score", type=float, default=0.5, help="detection score threshold")
    ap.add_argument("--out", default=None,
                    help="picture (default: <image stem>_plan.png in the working directory)")
    a = ap.parse_args(argv)

    def fail(message: str, code: int = 2) -> int:
        print(f"error: {message}", file=sys.stderr)
        return code

    try:
        got = _check_inputs(a)
    except InputError as e:
        return fail(str(e))

    import cv2

    from mtgrasp_jax.inference import Predictor
    from mtgrasp_jax.plan_picture import chosen_grasp, draw_plan
    from mtgrasp_jax.runtime import (
        GraspOptions,
        build_relation_tree,
        grasp_order,
        next_object,
        plan_robot_grasp,
        resolve_target,
    )
    from mtgrasp_jax.viz import save_image

    try:
        predictor = Predictor.from_workdir(a.ckpt)
    except (FileNotFoundError, ValueError) as e:
        return fail(f"--ckpt {a.ckpt}: {e}")
    names = predictor.class_names
    if a.target is not None and a.target not in names[1:]:
        return fail(f"--target {a.target!r}: not a class of this model ({', '.join(names[1:])})")
    image = got["image"]
    pred = predictor(image)
    det = pred.subset(pred.scores > a.score)
    print(f"{len(det)} detections with score > {a.score}:")
    for i in range(len(det)):
        x1, y1, x2, y2 = det.boxes[i]
        print(f"  [{i}] {names[det.classes[i]]:<14} {det.scores[i]:.2f}  box ({x1:.0f}, {y1:.0f}, "
              f"{x2:.0f}, {y2:.0f})")
    tree = build_relation_tree(det.relation_probs, det.scores, det.classes, names)
    print("\nmanipulation relationship tree:")
    print(tree.render())
    order, target_index, grasp, reason = [], None, None, ""
    if len(det):
        step = next_object(tree, a.target)
        order = grasp_order(tree, a.target)
        target_index, reason = resolve_target(tree, a.target), step.reason
        grasp = chosen_grasp(det, step.index)   # the robot grasp's choice too
        print(f"\nnext: [{step.index}] {names[det.classes[step.index]]} -- {step.reason}")
        print("order: " + " -> ".join(f"[{i}] {names[det.classes[i]]}" for i in order))
    out = a.out or default_out(a.image)
    picture = draw_plan(image, det, tree, order, target_index, grasp, target_name=a.target,
                        reason=reason)
    try:
        save_image(out, picture)
    except (OSError, cv2.error) as e:
        return fail(f"--out {out}: could not write the picture ({e})")
    print(f"\nwrote {out}")
    if got["depth"] is None:
        return 0
    if not len(det):
        print(f"\nno robot grasp: no detection with score > {a.score}")
        return 0
    try:
        options = GraspOptions(on_missing_depth="nearest", image_size=image.shape[:2],
                               depth_intrinsics=got["depth_intrinsics"])
        g = plan_robot_grasp(det, got["depth"], got["intrinsics"], got["transform"], a.target,
                             tree=tree, options=options)
    except ValueError as e:
        return fail(f"no robot grasp for --depth {a.depth}: {e}", code=1)
    print(f"\nrobot grasp ({got['frame']} frame):\n{g}")
    if g.depth_fallback:
        print(f"note: no valid depth inside the grasp rectangle; used the nearest valid depth "
              f"pixel ({g.pixel[0]:.0f}, {g.pixel[1]:.0f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
