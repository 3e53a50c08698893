"""Plan a grasp on one image with a trained model: detections, relationship tree, the plan.

    python demo.py --ckpt runs/synthetic --image cache/synthetic_default/JPEGImages/003000.jpg \
        --target disc [--depth depth.npy --intrinsics fx,fy,cx,cy] [--out demo.png]

Prints the detections (score > --score), the manipulation relationship tree, what to grasp next
for the target (and the whole predicted order) and writes an annotated picture: --out PATH, by
default <image stem>_plan.png in the working directory (never beside the image, which may be a
dataset's JPEGImages/). With --depth
(an .npy of metres, or a 16-bit PNG of millimetres) and --intrinsics it also turns the grasp
into a robot grasp (position, approach, closing direction, width) in the camera frame, or in
the robot frame with --calibration (a JSON {"image_points": [[u, v], ...], "depths": [...],
"robot_points": [[x, y, z], ...]} of >= 4 reference points).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _read_depth(path: str) -> np.ndarray:
    if path.endswith(".npy"):
        return np.load(path).astype(np.float64)
    import cv2

    d = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if d is None:
        raise ValueError(f"{path}: unreadable depth image")
    return d.astype(np.float64) / 1000.0


def default_out(image: str) -> str:
    """The picture's path without --out: ``<image stem>_plan.png`` in the working directory."""
    return Path(image).stem + "_plan.png"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True, help="training workdir")
    ap.add_argument("--image", required=True, help="RGB image file")
    ap.add_argument("--target", default=None, help="target class name (default: clear the scene)")
    ap.add_argument("--depth", default=None, help="aligned depth (.npy metres or PNG mm)")
    ap.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy of the depth camera")
    ap.add_argument("--calibration", default=None, help="JSON reference points (see above)")
    ap.add_argument("--score", type=float, default=0.5, help="detection score threshold")
    ap.add_argument("--out", default=None,
                    help="picture (default: <image stem>_plan.png in the working directory)")
    a = ap.parse_args(argv)

    from mtgrasp_jax.evaluation.model_eval import draw_prediction
    from mtgrasp_jax.inference import Predictor, load_image
    from mtgrasp_jax.runtime import build_relation_tree, grasp_order, next_object
    from mtgrasp_jax.viz import save_image

    try:
        image = load_image(a.image)
        predictor = Predictor.from_workdir(a.ckpt)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    names = predictor.class_names
    if a.target is not None and a.target not in names[1:]:
        print(f"error: --target {a.target!r}: not a class of this model ({', '.join(names[1:])})",
              file=sys.stderr)
        return 2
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
    if len(det):
        step = next_object(tree, a.target)
        order = grasp_order(tree, a.target)
        print(f"\nnext: [{step.index}] {names[det.classes[step.index]]} -- {step.reason}")
        print("order: " + " -> ".join(f"[{i}] {names[det.classes[i]]}" for i in order))
    if a.depth and len(det):
        from mtgrasp_jax.runtime import (
            CameraIntrinsics,
            fit_affine,
            fit_camera_to_robot,
            plan_robot_grasp,
        )

        if not a.intrinsics:
            print("error: --depth needs --intrinsics fx,fy,cx,cy", file=sys.stderr)
            return 2
        k = CameraIntrinsics(*[float(v) for v in a.intrinsics.split(",")])
        if a.calibration:
            c = json.loads(Path(a.calibration).read_text())
            transform = fit_camera_to_robot(np.array(c["image_points"]), np.array(c["depths"]),
                                            k, np.array(c["robot_points"]))
            frame = "robot"
        else:
            eye = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
            transform, frame = fit_affine(eye, eye), "camera"
        g = plan_robot_grasp(det, _read_depth(a.depth), k, transform, a.target, tree=tree,
                             on_missing_depth="nearest")
        print(f"\nrobot grasp ({frame} frame):\n{g}")
    out = a.out or default_out(a.image)
    save_image(out, draw_prediction(image, pred, names, a.score))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
