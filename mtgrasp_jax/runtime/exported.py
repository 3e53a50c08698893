"""Load and call a model exported by ``python -m mtgrasp_jax.export`` (no model code).

    model = ExportedModel.load("exported/")
    det = model(rgb_image)   # runtime.detections.Detections, original pixels, for the planner

Running the serialized StableHLO needs ``jax``/``jaxlib``; it is imported when a model is
loaded, not when this module is imported, so the rest of the runtime stays JAX-free. Nothing of
``mtgrasp_jax.model``, ``training`` or ``inference`` is imported.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mtgrasp_jax.runtime.detections import Detections
from mtgrasp_jax.runtime.prediction import unpad

FORMAT = "mtgrasp_jax.exported/1"


class ExportedModel:
    def __init__(self, exported, weights: list, metadata: dict):
        self.exported = exported
        self.weights = weights
        self.metadata = metadata
        self.class_names = tuple(metadata["class_names"])

    @classmethod
    def load(cls, path) -> ExportedModel:
        import jax

        path = Path(path)
        meta_path = path / "metadata.json"
        if not meta_path.exists():
            raise FileNotFoundError(f"{meta_path}: missing; is {path} an exported model?")
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{meta_path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        exported = jax.export.deserialize(bytearray((path / "predict.jaxexport").read_bytes()))
        with np.load(path / "weights.npz") as z:
            weights = [jax.device_put(z[f"w{i:05d}"]) for i in range(meta["num_weights"])]
        return cls(exported, weights, meta)

    def prepare(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(H, W, 3) uint8 RGB -> canvas (1, Hc, Wc, 3) float32, image_size (1, 2), scale."""
        from mtgrasp_jax.data.augment import resize_and_pad  # NumPy + OpenCV only

        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) RGB image, got shape {image.shape}")
        m = self.metadata
        canvas, _, _, scale, size = resize_and_pad(
            image, np.zeros((0, 4), np.float32), np.zeros((0, 5), np.float32),
            m["short_side"], m["max_size"], tuple(m["canvas"]))
        return canvas[None], np.asarray(size, np.int32)[None], float(scale)

    def raw(self, canvas: np.ndarray, image_size: np.ndarray) -> dict:
        """The padded outputs of ``predict`` (canvas pixels) as NumPy arrays."""
        out = self.exported.call(self.weights, canvas, image_size)
        return {k: np.asarray(v) for k, v in out.items()}

    def __call__(self, image: np.ndarray) -> Detections:
        canvas, size, scale = self.prepare(image)
        return unpad(self.raw(canvas, size), 0, scale, self.class_names,
                     image_size=image.shape[:2])
