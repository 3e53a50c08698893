"""The paper config's box arithmetic and relation pooling reach the network: py-faster-rcnn
anchors, "+1" proposal decoding and clipping, and caffe RoIPool in the relation branches, each
against the op it should use (the ops themselves are tested against the authors' rules in
tests/ops and tests/geometry)."""

import jax.numpy as jnp
import numpy as np
from tiny_setup import tiny_paper_config

from mtgrasp_jax.geometry.boxes import clip_to_image_plus_one
from mtgrasp_jax.layers.resnet import feature_size
from mtgrasp_jax.model.network import build_model
from mtgrasp_jax.ops.anchors import rpn_anchors, rpn_anchors_py_faster_rcnn
from mtgrasp_jax.ops.roi_pool import roi_pool_per_image
from mtgrasp_jax.training.step import init_state


def test_paper_network_uses_the_authors_anchors_proposals_and_relation_pooling(tiny_root):
    cfg = tiny_paper_config(tiny_root)
    assert cfg.model.box_convention == "py_faster_rcnn" and cfg.model.relation.pool_mode == "pool"
    model = build_model(cfg)
    state, _ = init_state(cfg, model)
    v = {"params": state.params, "frozen": state.frozen}
    h, w = (feature_size(n, "caffe") for n in cfg.data.canvas)
    r = cfg.model.rpn
    anchors = model.apply(v, method=lambda m: m.rpn.anchors())
    want = rpn_anchors_py_faster_rcnn(h, w, 16, r.base_size, tuple(r.scales), tuple(r.ratios))
    np.testing.assert_array_equal(anchors, want)
    assert not np.allclose(anchors, rpn_anchors(h, w, 16, r.base_size, tuple(r.scales),
                                                tuple(r.ratios)))

    # zero deltas: every proposal is an anchor widened by one pixel ([x1, y1, x2 + 1, y2 + 1]),
    # clipped to the last pixel of the image
    a = anchors.shape[0]
    size = np.array([[80, 90]], np.int32)
    logits = jnp.asarray(np.random.default_rng(0).permutation(a)[None].astype(np.float32))
    props, valid = model.apply(v, logits, jnp.zeros((1, a, 4)), size, 30, 10,
                               method=lambda m, *x: m.propose(*x))
    cand = clip_to_image_plus_one(anchors + np.array([0, 0, 1, 1], np.float32), 80.0, 90.0)
    for box in np.asarray(props)[0][np.asarray(valid)[0]]:
        assert np.min(np.abs(cand - box).max(-1)) < 1e-4
    assert np.asarray(props)[0, :, 2].max() <= 89.0 and np.asarray(props)[0, :, 3].max() <= 79.0

    feats = jnp.asarray(np.random.default_rng(1).normal(size=(1, h, w, 64)), jnp.float32)
    boxes = jnp.array([[[4.0, 6.0, 50.0, 40.0], [30.0, 20.0, 90.0, 80.0]]])
    got = model.apply(v, feats, boxes, method=lambda m, f, b: m.relation.pooler(f, b))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(
        roi_pool_per_image(feats, boxes, cfg.model.roi.pool_size, 1 / 16)).reshape(got.shape))
