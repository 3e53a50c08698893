"""Inference: the jitted fixed-canvas ``predict`` and a host-side wrapper for any image.

* :func:`make_predict_fn` -> ``predict(variables, images, image_size)``, one ``jax.jit`` for the
  config's canvas: images (B, Hc, Wc, 3) float32 RGB 0..255, image_size (B, 2) int32 -> padded,
  fixed-size outputs in canvas pixels (see ``MultiTaskNet.predict``): up to
  ``test.max_detections`` detections after class-wise NMS (``test.nms_iou``), each with its
  top-``grasp.top_n`` grasps, and relation probabilities for ordered pairs among the first
  ``relation.max_objects`` detections with score > ``relation.score_threshold``, the two
  directions of a pair averaged (``model.network.combine_directions``).
* :class:`Predictor`: loads a training workdir (config + latest checkpoint), takes an RGB image
  of any size (resize + pad to the canvas), and returns a :class:`Prediction` of NumPy arrays in
  ORIGINAL image pixels.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.labels import NONE, NUM_RELATIONS
from mtgrasp_jax.model.network import MultiTaskNet


def make_predict_fn(model: MultiTaskNet):
    """The jitted inference function ``(variables, images, image_size) -> dict``."""

    def predict(variables, images, image_size):
        return model.apply(variables, images.astype(jnp.float32), image_size,
                           method=MultiTaskNet.predict)

    return jax.jit(predict)


@dataclasses.dataclass(frozen=True)
class Prediction:
    """One image's detections (sorted by score), in original image pixels.

    boxes (N, 4) x1y1x2y2; classes (N,) int; scores (N,); grasps (N, T, 5) each detection's
    top-T candidates by score; grasp_scores (N, T); relation_probs (N, N, 3): the combined
    probabilities (PARENT, CHILD, NONE) of the pair (i, j); pairs outside the relation slots or
    below the relation score threshold are certain NONE; relation_valid (N, N) marks the pairs
    the network scored.
    """

    boxes: np.ndarray
    classes: np.ndarray
    scores: np.ndarray
    grasps: np.ndarray
    grasp_scores: np.ndarray
    relation_probs: np.ndarray
    relation_valid: np.ndarray

    def relation_matrix(self) -> np.ndarray:
        """(N, N) int relation ids: argmax of the combined probabilities on scored pairs."""
        rel = np.argmax(self.relation_probs, axis=-1).astype(np.int32)
        return np.where(self.relation_valid, rel, NONE).astype(np.int32)


def unpad(out: dict, index: int, scale: float) -> Prediction:
    """The ``index``-th image of a padded ``predict`` output, back in original pixels."""
    valid = np.asarray(out["valid"][index], bool)
    keep = np.flatnonzero(valid)
    n = len(keep)
    grasps = np.asarray(out["grasps"][index], np.float64)[keep].copy()
    grasps[..., :4] /= scale
    d = out["relations"].shape[1]
    probs = np.zeros((n, n, NUM_RELATIONS))
    probs[..., NONE] = 1.0
    rvalid = np.zeros((n, n), bool)
    slots = keep[keep < d]
    m = len(slots)  # the valid detections are the first ones (sorted by score)
    probs[:m, :m] = np.asarray(out["relations"][index], np.float64)[np.ix_(slots, slots)]
    rvalid[:m, :m] = np.asarray(out["relation_valid"][index], bool)[np.ix_(slots, slots)]
    probs[~rvalid] = np.eye(NUM_RELATIONS)[NONE]
    return Prediction(
        boxes=np.asarray(out["boxes"][index], np.float64)[keep] / scale,
        classes=np.asarray(out["classes"][index])[keep].astype(np.int32),
        scores=np.asarray(out["scores"][index], np.float64)[keep],
        grasps=grasps, grasp_scores=np.asarray(out["grasp_scores"][index], np.float64)[keep],
        relation_probs=probs, relation_valid=rvalid)


class Predictor:
    """Host-side inference for images of any size with a trained model.

    ``Predictor.from_workdir(DIR)`` restores the latest (or a given) checkpoint of a training
    workdir; ``predictor(image)`` takes (H, W, 3) uint8 RGB and returns a :class:`Prediction`.
    """

    def __init__(self, config, variables, model: MultiTaskNet | None = None):
        from mtgrasp_jax.data.sources import class_list
        from mtgrasp_jax.training.step import build_model

        self.config = config
        self.model = model or build_model(config)
        self.variables = variables
        self.class_names = class_list(config)
        self.predict_fn = make_predict_fn(self.model)

    @classmethod
    def from_workdir(cls, workdir, step: int | None = None) -> Predictor:
        from mtgrasp_jax.training.checkpoint import Checkpointer, load_config
        from mtgrasp_jax.training.step import build_model, init_state

        config = load_config(workdir)
        config.model.backbone_weights = ""  # the checkpoint holds every weight
        model = build_model(config)
        abstract = jax.eval_shape(lambda: init_state(config, model)[0])
        ckpt = Checkpointer(workdir, keep=config.train.keep_checkpoints)
        try:
            state, _ = ckpt.restore(abstract, step)
        finally:
            ckpt.close()
        return cls(config, {"params": state.params, "frozen": state.frozen}, model)

    def prepare(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(H, W, 3) uint8 RGB -> canvas (Hc, Wc, 3) float32, image_size (2,) int32, scale."""
        from mtgrasp_jax.data.augment import resize_and_pad

        d = self.config.data
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) RGB image, got shape {image.shape}")
        canvas, _, _, scale, size = resize_and_pad(
            image, np.zeros((0, 4), np.float32), np.zeros((0, 5), np.float32),
            d.short_side, d.max_size, tuple(d.canvas))
        return canvas, np.asarray(size, np.int32), float(scale)

    def __call__(self, image: np.ndarray) -> Prediction:
        canvas, size, scale = self.prepare(image)
        out = jax.device_get(self.predict_fn(self.variables, canvas[None], size[None]))
        return unpad(out, 0, scale)


def load_image(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an image file; a clear error if unreadable."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{Path(path)}: unreadable image")
    return bgr[:, :, ::-1].copy()
