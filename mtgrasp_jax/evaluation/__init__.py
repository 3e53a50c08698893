"""Evaluation: detection AP, mAP with grasp, relationship metrics, reports (docs/metrics.md).

Main entry: ``evaluate_predictions(records, predictions, class_names, ..., protocol=...)`` on
``{image_id: ImagePrediction}``; ``predictions.load_predictions`` reads the JSON form.
``protocol`` is ``"ours"`` (docs/metrics.md) or ``"authors"``, the rules of the authors'
evaluation code (``protocol.py``, docs/metrics.md#protocols).
"""

from mtgrasp_jax.evaluation.metrics import evaluate_predictions
from mtgrasp_jax.evaluation.predictions import (
    ImagePrediction,
    PredictionFormatError,
    load_predictions,
    save_predictions,
)

__all__ = [
    "ImagePrediction",
    "PredictionFormatError",
    "evaluate_predictions",
    "load_predictions",
    "save_predictions",
]
