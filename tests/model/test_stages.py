"""The network's stages: built once from the config with plain values, the checkpoints'
parameter paths, and the train step's sum of their typed loss terms."""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import ml_collections
import numpy as np
from tiny_setup import tiny_paper_config

from mtgrasp_jax.model.network import TrainOutputs, build_model
from mtgrasp_jax.perception.dedup import DedupLoss
from mtgrasp_jax.perception.detection import DetectionLoss
from mtgrasp_jax.perception.grasp import GraspLoss
from mtgrasp_jax.perception.rpn import RPNLoss
from mtgrasp_jax.reasoning.relation import RelationLoss
from mtgrasp_jax.train_state.state import dummy_batch
from mtgrasp_jax.training.step import compute_losses

STAGES = ("rpn", "objects", "grasp", "relation", "dedup")


def _plain(value) -> bool:
    if isinstance(value, (ml_collections.ConfigDict, ml_collections.FrozenConfigDict, dict,
                          list, nn.Module)):
        return False
    if isinstance(value, tuple):
        return all(_plain(v) for v in value)
    return True


def _stages(config):
    model = build_model(config)
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), dummy_batch(config, 1),
                                               jax.random.key(1),
                                               method=type(model).train_outputs))
    bound = model.bind(jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes))
    return {name: getattr(bound, name) for name in STAGES}, shapes


def test_stage_fields_are_plain_values(tiny, tiny_root):
    for config in (tiny, tiny_paper_config(tiny_root)):
        config.model.dedup.enabled = True
        stages, _ = _stages(config)
        for name, stage in stages.items():
            for f in dataclasses.fields(stage):
                if f.name in ("parent", "name"):
                    continue
                value = getattr(stage, f.name)
                assert _plain(value), f"{name}.{f.name} = {type(value).__name__}"


def test_stages_keep_the_checkpoint_parameter_paths(tiny, tiny_root):
    tiny.model.dedup.enabled = True
    tiny.model.relation.pixel_size = 8
    tiny.model.relation.region_stats = True
    _, shapes = _stages(tiny)
    kind, rkind = tiny.model.roi.head, tiny.model.relation.head
    want = {"backbone", "rpn", f"obj_{kind}", "object_head", "grasp_head", "relation_head",
            "rel_region", "rel_pixels", "dedup_head",
            *(f"rel_{rkind}_{s}" for s in ("o1", "o2", "union"))}
    assert set(shapes["params"]) == want
    paper = tiny_paper_config(tiny_root)
    _, shapes = _stages(paper)
    assert set(shapes["params"]) == {"backbone", "rpn", "obj_conv5", "object_head",
                                     "grasp_head", "relation_head", "rel_conv5_o1",
                                     "rel_conv5_o2", "rel_conv5_union"}
    assert "layer4" in shapes["params"]["obj_conv5"]


def _outputs(dedup):
    f = np.float32
    return TrainOutputs(RPNLoss(f(0.5), f(0.25)), DetectionLoss(f(2.0), f(0.125)),
                        GraspLoss(f(1.5), f(0.75)),
                        RelationLoss(f(3.0), np.ones((1, 2), bool), None),
                        DedupLoss(f(0.625)) if dedup else None, np.array([4]))


def test_the_train_step_sums_the_stages_terms_with_the_configured_weights(tiny):
    tiny.loss.grasp_weight, tiny.loss.relation_weight, tiny.loss.dedup_weight = 2.0, 0.5, 4.0
    total, terms = compute_losses(_outputs(dedup=False), tiny)
    assert terms == dict(rpn_cls=0.5, rpn_box=0.25, rcnn_cls=2.0, rcnn_box=0.125, grasp_cls=1.5,
                         grasp_reg=0.75, relation=3.0)
    np.testing.assert_allclose(total, 0.5 + 0.25 + 2.0 + 0.125 + 2.0 * 2.25 + 0.5 * 3.0)
    total_d, terms_d = compute_losses(_outputs(dedup=True), tiny)
    assert terms_d["dedup"] == 0.625
    np.testing.assert_allclose(total_d, total + 4.0 * 0.625)
