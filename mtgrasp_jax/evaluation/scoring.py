"""Score a prediction JSON file on a dataset split: what ``evaluate.py --predictions`` runs.

``evaluate_prediction_file`` reads and validates the file (``predictions.load_predictions``)
against the split's records and computes every metric (``metrics.evaluate_predictions``;
definitions in docs/metrics.md). ``class_list_for_root`` picks the class list of a data root:
the built-in synthetic scenes (their generator's manifest at the root) use the synthetic list,
anything else the VMRD list, unless a list is named.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from mtgrasp_jax.evaluation.metrics import evaluate_predictions
from mtgrasp_jax.evaluation.predictions import ImagePrediction, load_predictions
from mtgrasp_jax.evaluation.protocol import OURS
from mtgrasp_jax.evaluation.relations import RELATION_SCORE_THRESHOLD


def class_list_for_root(data_root: str | os.PathLike,
                        name: str | None = None) -> tuple[str, tuple[str, ...]]:
    """``(name, class names)`` of the class list for the dataset at ``data_root``.

    ``name`` ('vmrd' or 'synthetic') is used when given; ``None`` means 'synthetic' for a root
    written by the synthetic generator (``data.synthetic.read_manifest`` finds its manifest)
    and 'vmrd' otherwise (docs/data.md).
    """
    from mtgrasp_jax.data.vmrd import default_class_list
    from mtgrasp_jax.labels import class_list_by_name

    if name is None:
        name = default_class_list(data_root)
    return name, tuple(class_list_by_name(name))


def evaluate_prediction_file(predictions_path: str | os.PathLike, records,
                             class_names: Sequence[str],
                             relation_score_threshold: float = RELATION_SCORE_THRESHOLD,
                             protocol: str = OURS) -> dict:
    """Load + validate a prediction JSON against the split's ``records`` and evaluate it.

    ``protocol``: ``"ours"`` or ``"authors"`` (``protocol.py``). Raises
    ``predictions.PredictionFormatError`` for malformed input (including an image id not in the
    split).
    """
    preds: dict[str, ImagePrediction] = load_predictions(
        predictions_path, class_names, image_ids=[r.image_id for r in records])
    return evaluate_predictions(records, preds, class_names, relation_score_threshold,
                                protocol)
