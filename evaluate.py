"""Evaluate with the paper's metrics (docs/metrics.md); the logic is in ``mtgrasp_jax/evaluation``.

Two modes:

    python evaluate.py --ckpt DIR [--split test] [--data-root PATH] [--out FILE]
    python evaluate.py --predictions preds.json --data-root PATH [--split test]
        [--classes vmrd|synthetic] [--relation-score-threshold 0.5] [--reference-gt-counting]
        [--out metrics.json]

``--ckpt`` runs the trained model of a training workdir over the split (its own data unless
``--data-root`` is given), prints Tables I and II, and writes ``DIR/eval/metrics.json`` (or
``--out``), ``DIR/eval/predictions.json`` and pictures of a few images under ``DIR/eval/``.

``--predictions`` scores a prediction JSON (format in ``mtgrasp_jax/evaluation/predictions.py``)
on the split of ``--data-root`` (layout in docs/data.md). The class list is ``--classes``, by
default the synthetic one for the built-in synthetic scenes (the generator's manifest is at
their root) and VMRD's otherwise. Prints Tables I and II and writes the metrics JSON (default:
``metrics.json`` beside the predictions).
Exit status: 0 on success, 2 for bad arguments or malformed input (the message names the file,
the image and the field).
"""

from __future__ import annotations

import argparse
import os
import sys


def build_parser() -> argparse.ArgumentParser:
    from mtgrasp_jax.evaluation.relations import RELATION_SCORE_THRESHOLD

    p = argparse.ArgumentParser(
        description="Score saved predictions (JSON) on a VMRD-layout split: detection mAP, "
                    "mAP with grasp, relationship metrics (docs/metrics.md).")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--ckpt", help="training workdir: evaluate its latest checkpoint")
    mode.add_argument("--predictions", help="prediction JSON to score")
    p.add_argument("--step", type=int, default=None, help="--ckpt: checkpoint step (latest)")
    p.add_argument("--pictures", type=int, default=6, help="--ckpt: images to draw (6)")
    p.add_argument("--data-root", default=None,
                   help="VMRD-layout dataset root, docs/data.md (required with --predictions; "
                        "with --ckpt it replaces the data of the training config)")
    p.add_argument("--split", default="test", help="ImageSets/Main/<split>.txt (default test)")
    p.add_argument("--classes", choices=("vmrd", "synthetic"), default=None,
                   help="--predictions: class list (default: synthetic for the built-in "
                        "synthetic scenes, else vmrd)")
    p.add_argument("--relation-score-threshold", type=float, default=RELATION_SCORE_THRESHOLD,
                   help="relationship metrics use detections with score > this (default "
                        f"{RELATION_SCORE_THRESHOLD})")
    p.add_argument("--reference-gt-counting", action="store_true",
                   help="mAP with grasp: count a class's GT only in images with a detection of "
                        "that class (the authors' code)")
    p.add_argument("--gt-box-relations", action="store_true",
                   help="--ckpt: also run the relation head on the ground-truth boxes "
                        "(a diagnostic of the relation head alone; metrics key gt_box_relations)")
    p.add_argument("--out", default=None,
                   help="metrics JSON path (default: metrics.json beside --predictions)")
    return p


def read_records(data_root: str, split: str, classes):
    from mtgrasp_jax.data.vmrd import VMRDReader

    return VMRDReader(data_root, classes=classes).read_split(split)


def score_predictions(args) -> int:
    from mtgrasp_jax.atomic import write_json_atomic
    from mtgrasp_jax.evaluation.predictions import PredictionFormatError
    from mtgrasp_jax.evaluation.report import format_report
    from mtgrasp_jax.evaluation.scoring import class_list_for_root, evaluate_prediction_file

    classes_name, classes = class_list_for_root(args.data_root, args.classes)
    try:
        records = read_records(args.data_root, args.split, classes)
    except (OSError, ValueError) as e:
        print(f"error: {args.data_root} ({args.split}): {e}", file=sys.stderr)
        return 2
    try:
        metrics = evaluate_prediction_file(
            args.predictions, records, classes, args.relation_score_threshold,
            args.reference_gt_counting)
    except PredictionFormatError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    metrics["predictions"] = os.path.abspath(args.predictions)
    metrics["data_root"] = os.path.abspath(args.data_root)
    metrics["split"] = args.split
    metrics["classes"] = classes_name
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.predictions)),
                                   "metrics.json")
    print(format_report(metrics, setting=os.path.basename(args.predictions)))
    write_json_atomic(out, metrics)
    print(f"\nwrote {out}")
    return 0


def evaluate_model(args) -> int:
    from mtgrasp_jax.atomic import write_json_atomic
    from mtgrasp_jax.data.sources import DataRootError
    from mtgrasp_jax.evaluation.model_eval import evaluate_checkpoint
    from mtgrasp_jax.evaluation.report import format_report

    if not os.path.isdir(args.ckpt):
        print(f"error: --ckpt {args.ckpt}: no such directory", file=sys.stderr)
        return 2
    try:
        metrics = evaluate_checkpoint(
            args.ckpt, split=args.split, data_root=args.data_root,
            relation_score_threshold=args.relation_score_threshold,
            reference_gt_counting=args.reference_gt_counting, num_pictures=args.pictures,
            step=args.step, gt_box_relations=args.gt_box_relations)
    except (DataRootError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = args.out or os.path.join(args.ckpt, "eval", "metrics.json")
    if args.out:
        write_json_atomic(out, metrics)
    print(format_report(metrics, setting=os.path.basename(os.path.normpath(args.ckpt))))
    print(f"\nwrote {out} (predictions and pictures in {os.path.join(args.ckpt, 'eval')})")
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.ckpt:
        return evaluate_model(args)
    if not args.data_root:
        parser.error("--predictions needs --data-root")
    return score_predictions(args)


if __name__ == "__main__":
    sys.exit(main())
