"""The values the network's config sections may take, checked in one place before it is built.

``check_model_config(model_cfg)`` raises ``ValueError`` naming the field, the value and the
allowed ones; ``MultiTaskNet.setup`` calls it.
"""

from __future__ import annotations

from mtgrasp_jax.perception import grasp
from mtgrasp_jax.reasoning import relation

ROI_HEADS = ("conv5", "mlp")
POOL_MODES = ("align", "align_avg")   # torchvision RoIAlign; the authors' RoIAlignAvg
STEM_POOLS = ("pytorch", "caffe")     # layers/resnet.max_pool_3x3_s2
# Box arithmetic: "continuous" (0-based continuous pixels, docs/conventions.md) or
# "py_faster_rcnn" (the authors': their rounded anchors, "+1" widths in the RPN and detection
# targets, decoding, clipping to the last pixel and NMS IoU).
BOX_CONVENTIONS = ("continuous", "py_faster_rcnn")
RELATION_POOL_MODES = ("roi", "pool")   # the object pooling (roi.pool_mode); caffe RoIPool
# How predict reads a pair's two directions: "averaged" (each pair with the mirror of its
# reverse, labels.combine_directions) or "class_major" (the authors' test code: only the
# direction (i, j) with i first in class-major order, class index then score).
RELATION_DIRECTIONS = ("averaged", "class_major")


def check_model_config(model_cfg) -> None:
    """ValueError for a ``model`` config section the network cannot build: an unknown
    ``roi.head`` / ``relation.head`` / ``roi.pool_mode`` / ``backbone.stem_pool`` /
    ``grasp.trunk_norm`` / ``grasp.mining`` / ``grasp.reg_norm`` / ``relation.mlp_norm`` /
    ``relation.online_source`` / ``relation.online_match``, a ``grasp.clamp_centres`` that is not
    a bool, ``relation.online_proposals`` < 1, or ``relation.box_masks`` without the "mlp"
    relation head (the masks join the union branch as two extra channels of its flattened
    input)."""
    for section in ("roi", "relation"):
        kind = model_cfg[section].head
        if kind not in ROI_HEADS:
            raise ValueError(f"model.{section}.head must be one of {ROI_HEADS}, got {kind!r}")
    if model_cfg.roi.pool_mode not in POOL_MODES:
        raise ValueError(f"model.roi.pool_mode must be one of {POOL_MODES}, got "
                         f"{model_cfg.roi.pool_mode!r}")
    if model_cfg.box_convention not in BOX_CONVENTIONS:
        raise ValueError(f"model.box_convention must be one of {BOX_CONVENTIONS}, got "
                         f"{model_cfg.box_convention!r}")
    if model_cfg.relation.pool_mode not in RELATION_POOL_MODES:
        raise ValueError(f"model.relation.pool_mode must be one of {RELATION_POOL_MODES}, got "
                         f"{model_cfg.relation.pool_mode!r}")
    if model_cfg.test.relation_directions not in RELATION_DIRECTIONS:
        raise ValueError(f"model.test.relation_directions must be one of {RELATION_DIRECTIONS}, "
                         f"got {model_cfg.test.relation_directions!r}")
    if model_cfg.grasp.decode not in grasp.DECODES:
        raise ValueError(f"model.grasp.decode must be one of {grasp.DECODES}, got "
                         f"{model_cfg.grasp.decode!r}")
    if model_cfg.grasp.trunk_norm not in grasp.TRUNK_NORMS:
        raise ValueError(f"model.grasp.trunk_norm must be one of {grasp.TRUNK_NORMS}, got "
                         f"{model_cfg.grasp.trunk_norm!r}")
    if model_cfg.grasp.mining not in grasp.MININGS:
        raise ValueError(f"model.grasp.mining must be one of {grasp.MININGS}, got "
                         f"{model_cfg.grasp.mining!r}")
    if model_cfg.grasp.reg_norm not in grasp.REG_NORMS:
        raise ValueError(f"model.grasp.reg_norm must be one of {grasp.REG_NORMS}, got "
                         f"{model_cfg.grasp.reg_norm!r}")
    if not isinstance(model_cfg.grasp.clamp_centres, bool):
        raise ValueError("model.grasp.clamp_centres must be True or False, got "
                         f"{model_cfg.grasp.clamp_centres!r}")
    if model_cfg.relation.mlp_norm not in relation.MLP_NORMS:
        raise ValueError(f"model.relation.mlp_norm must be one of {relation.MLP_NORMS}, got "
                         f"{model_cfg.relation.mlp_norm!r}")
    rel = model_cfg.relation
    if rel.online_source not in relation.ONLINE_SOURCES:
        raise ValueError(f"model.relation.online_source must be one of "
                         f"{relation.ONLINE_SOURCES}, got {rel.online_source!r}")
    if rel.online_match not in relation.ONLINE_MATCHES:
        raise ValueError(f"model.relation.online_match must be one of "
                         f"{relation.ONLINE_MATCHES}, got {rel.online_match!r}")
    if int(rel.online_proposals) < 1:
        raise ValueError(f"model.relation.online_proposals must be >= 1, got "
                         f"{rel.online_proposals!r}")
    if model_cfg.backbone.stem_pool not in STEM_POOLS:
        raise ValueError(f"model.backbone.stem_pool must be one of {STEM_POOLS}, got "
                         f"{model_cfg.backbone.stem_pool!r}")
    if model_cfg.relation.box_masks and model_cfg.relation.head != "mlp":
        raise ValueError("model.relation.box_masks needs model.relation.head = 'mlp' (the masks "
                         "are two extra input channels of the union branch's MLP), got "
                         f"{model_cfg.relation.head!r}")
