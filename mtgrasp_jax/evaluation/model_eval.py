"""Run a trained model over a split and score it with the paper's metrics.

``evaluate_checkpoint(workdir, ...)`` restores the workdir's checkpoint, predicts every image of
the split at batch 1 without augmentation (progress on stderr), scores the predictions with
``evaluation.metrics.evaluate_predictions``, measures the whole inference's frames per second
(image in, NumPy detections + grasps + relations out; after one warm-up image), and writes the
folder ``out_dir`` (default ``outputs.checkpoint_folder``: ``workdir/eval`` for the default
settings, ``workdir/eval_<settings>`` otherwise): ``metrics.json``, ``predictions.json`` (the
same JSON format ``evaluate.py --predictions`` scores) and pictures ``<image id>.png`` of the
first few images. The folder must be new or one the same evaluation wrote before
(``outputs.checkpoint_folder_problem``; ``ValueError`` with its line before the first image is
predicted); it is written at the end, replacing the earlier one whole by an atomic swap.
``metrics.json`` records under ``"evaluation"`` which evaluation wrote it (``outputs``).

The top-1 grasp of a detection (for mAP with grasp) is its highest-scoring candidate; the
pictures show the robot's choice (``runtime.grasp_selection``: of the top 3, the one closest to
the box centre). The relation of a pair is the argmax of the two directions' averaged
probabilities (``labels.combine_directions``).

The split is read and checked (``data.vmrd.VMRDReader.read_split``; under ``protocol="authors"`` the
one-sided relations of its annotations too, ``annotated_relations.read_one_sided``) before the
first image is predicted, so bad data stops the run at once.

Several processes (``jax.distributed``, ``evaluate.py --distributed``): process ``p`` of N
predicts images ``p, p+N, p+2N, ...`` of the split (and draws the pictures among them), the
predictions and pictures are gathered to process 0, which scores them and writes the folder;
the metrics are those of one process (``fps`` is the images over the processes' summed inference
seconds, the rate of one process). The other processes write nothing and return None.
"""

from __future__ import annotations

import pickle
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mtgrasp_jax import distributed
from mtgrasp_jax.atomic import atomic_output_folder, write_bytes_atomic, write_json_atomic
from mtgrasp_jax.evaluation.annotated_relations import read_one_sided
from mtgrasp_jax.evaluation.metrics import evaluate_predictions
from mtgrasp_jax.evaluation.outputs import (
    MARKER_KEY,
    checkpoint_folder,
    checkpoint_folder_problem,
    checkpoint_identity,
)
from mtgrasp_jax.evaluation.predictions import ImagePrediction, save_predictions
from mtgrasp_jax.evaluation.protocol import AUTHORS, OURS, check_protocol
from mtgrasp_jax.evaluation.relations import RELATION_SCORE_THRESHOLD, gt_box_relation_scores
from mtgrasp_jax.runtime.prediction import relation_matrix


def to_image_prediction(det) -> ImagePrediction:
    """``runtime.detections.Detections`` -> the metrics' ``ImagePrediction`` (top-1 grasp)."""
    grasps = det.grasps[:, 0] if det.grasps.shape[1] else np.full((len(det), 5), np.nan)
    return ImagePrediction(boxes=det.boxes, classes=det.classes, scores=det.scores,
                           grasps=grasps, relations=relation_matrix(det))


def draw_prediction(image, pred, class_names, score_threshold=0.5) -> np.ndarray:
    """Detections above the threshold with class and score, each one's selected grasp, and the
    relationship tree beside them: (H, W', 3) uint8 RGB."""
    from mtgrasp_jax.runtime.grasp_selection import select_grasps
    from mtgrasp_jax.viz import draw_relation_graph, draw_scene, hstack

    keep = np.flatnonzero(pred.scores > score_threshold)
    boxes = pred.boxes[keep]
    _, grasp = select_grasps(pred.grasps[keep], pred.grasp_scores[keep], boxes, top_n=3)
    ok = np.all(np.isfinite(grasp), axis=1)
    rel = relation_matrix(pred)[np.ix_(keep, keep)]
    scene = draw_scene(image, boxes, pred.classes[keep], class_names, grasps=grasp[ok],
                       grasp_owner=np.flatnonzero(ok), relations=rel, scores=pred.scores[keep])
    h = image.shape[0]
    graph = draw_relation_graph(rel, pred.classes[keep], class_names,
                                size=(h, max(240, int(h * 0.8))), scores=pred.scores[keep])
    return hstack([scene, graph])


def relations_on_gt_boxes(predictor, records, log=None) -> dict:
    """``evaluation.relations.gt_box_relation_scores`` of the model's relation head run on each
    image's ground-truth boxes (images with more objects than relation slots are skipped and
    counted in ``skipped_images``)."""
    d = int(predictor.config.model.relation.max_objects)
    rels, skipped = {}, 0
    for rec in records:
        if rec.num_objects > d:
            skipped += 1
            continue
        rels[rec.image_id] = predictor.relations_on_boxes(rec.load_image(), rec.boxes)
    kept = [r for r in records if r.num_objects <= d]
    out = gt_box_relation_scores(kept, rels)
    out["skipped_images"] = skipped
    if log is not None:
        print(f"relations on ground-truth boxes: {out['pair_acc']:.1f}% of pairs, "
              f"{out['image_acc']:.1f}% of images, on top {out['on_top_acc']:.1f}%", file=log)
    return out


@dataclass(frozen=True)
class EvalOptions:
    """What :func:`evaluate_checkpoint` measures: the relation score threshold, the metric
    ``protocol`` (``OURS`` or ``AUTHORS``, ``evaluation/protocol.py``), the number of pictures
    drawn (the first images of the split) and whether the relation head is also scored on the
    ground-truth boxes."""

    relation_score_threshold: float = RELATION_SCORE_THRESHOLD
    protocol: str = OURS
    num_pictures: int = 6
    gt_box_relations: bool = False


def evaluate_checkpoint(workdir, split: str | None = None, data_root: str | None = None,
                        out_dir=None, *, options: EvalOptions = EvalOptions(),
                        step: int | None = None, log=None) -> dict | None:
    """Evaluate ``workdir``'s checkpoint (``step``, default the latest) on ``split`` (default
    the config's test split) of its data or of ``data_root``, as ``options`` says
    (:class:`EvalOptions`), and write the folder ``out_dir`` (module docstring). Returns the
    metrics (percent, ``metrics.evaluate_predictions``, plus ``fps``, ``checkpoint``, ``split``,
    ``evaluation`` and, with ``gt_box_relations``, the relation head on the ground-truth boxes)
    on process 0, None on the others."""
    from mtgrasp_jax.data.sources import class_list, dataset_root
    from mtgrasp_jax.data.vmrd import VMRDReader
    from mtgrasp_jax.inference import Predictor

    o = options
    check_protocol(o.protocol)
    log = log or sys.stderr
    predictor = Predictor.from_workdir(workdir, step=step)
    config = predictor.config
    split = split or config.data.test_split
    out_dir = Path(out_dir) if out_dir else checkpoint_folder(
        workdir, o.protocol, split, step, data_root, o.relation_score_threshold)
    identity = checkpoint_identity(workdir, out_dir, step, split, data_root, o.protocol,
                                   o.relation_score_threshold)
    problem = checkpoint_folder_problem(out_dir, identity, flag=None)
    if problem is not None:
        raise ValueError(problem)
    if data_root:
        records = VMRDReader(data_root, classes=predictor.class_names).read_split(split)
    else:
        records = VMRDReader(dataset_root(config), classes=class_list(config),
                             strict=config.data.strict).read_split(split)
    one_sided = read_one_sided(records) if o.protocol == AUTHORS else None

    shares = [pickle.loads(b) for b in distributed.gather_bytes(
        pickle.dumps(_predict_share(predictor, records, o, log)))]
    if not distributed.is_primary():
        return None
    gathered = {k: v for share, _, _ in shares for k, v in share.items()}
    preds = {rec.image_id: gathered[rec.image_id] for rec in records}
    seconds = sum(s for _, s, _ in shares)
    pictures = {k: v for _, _, share in shares for k, v in share.items()}
    metrics = evaluate_predictions(records, preds, predictor.class_names,
                                   o.relation_score_threshold, o.protocol, one_sided)
    metrics["fps"] = len(records) / max(seconds, 1e-9)
    if o.gt_box_relations:
        metrics["gt_box_relations"] = relations_on_gt_boxes(predictor, records, log)
    metrics["checkpoint"] = str(Path(workdir).absolute())
    metrics["split"] = split
    metrics[MARKER_KEY] = {**identity, "pictures": sorted(pictures)}
    with atomic_output_folder(
            out_dir, lambda: checkpoint_folder_problem(out_dir, identity, flag=None)) as tmp:
        for name, png in pictures.items():
            write_bytes_atomic(tmp / name, png)
        save_predictions(tmp / "predictions.json", preds, predictor.class_names)
        write_json_atomic(tmp / "metrics.json", metrics)
    return metrics


def _predict_share(predictor, records, o: EvalOptions, log):
    """This process's share of ``records`` (every N-th from its index), predicted ->
    (image id -> ``ImagePrediction``, seconds of inference, picture file name -> PNG bytes of
    the images among the first ``o.num_pictures``); a progress line on ``log``."""
    import cv2

    rank, count = distributed.process_index(), distributed.process_count()
    mine = list(range(rank, len(records), count))
    who = f" (process {rank}/{count})" if count > 1 else ""
    local: dict[str, ImagePrediction] = {}
    pictures: dict[str, bytes] = {}   # image id -> PNG
    seconds = 0.0
    t_start = time.time()
    for k, n in enumerate(mine):
        rec = records[n]
        image = rec.load_image()
        if k == 0:
            predictor(image)  # warm-up: compilation is not inference time
        t = time.perf_counter()
        pred = predictor(image)
        seconds += time.perf_counter() - t
        local[rec.image_id] = to_image_prediction(pred)
        if n < o.num_pictures:
            drawn = draw_prediction(image, pred, predictor.class_names,
                                    o.relation_score_threshold)
            ok, png = cv2.imencode(".png", np.ascontiguousarray(drawn[:, :, ::-1]))
            if not ok:
                raise OSError(f"{rec.image_id}: could not encode its picture as PNG")
            pictures[rec.image_id.replace("/", "_").replace("\\", "_") + ".png"] = png.tobytes()
        if (k + 1) % 25 == 0 or k + 1 == len(mine):
            rate = (k + 1) / max(time.time() - t_start, 1e-9)
            print(f"\reval{who} {k + 1}/{len(mine)} images | {rate:.1f} img/s | ETA "
                  f"{(len(mine) - k - 1) / max(rate, 1e-9):.0f}s", end="", file=log,
                  flush=True)
    print(file=log)
    return local, seconds, pictures
