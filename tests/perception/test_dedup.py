"""Learned duplicate suppression (``model.dedup``, ``perception/dedup.py``).

* ``pair_geometry`` against a loop transcription of its formulas on random boxes;
* the duplicate targets' matching (``geometry.matching.greedy_one_to_one_match`` in JAX, on
  float32 IoU with padding) against the evaluation's NumPy matching on random scenes;
* ``dedup.duplicate_targets`` on a hand-made scene, ``rescore`` and ``duplicate_loss`` on
  hand-worked values;
* the network with the option on: the head's weights exist, the online train step trains
  them with a finite loss, and ``predict``'s scores follow s_j (1 - max_i p(i, j)) (a NumPy
  transcription), re-sorted with each detection's box and class;
* ``dedup_head.onnx`` against the Flax head on random inputs (onnxruntime).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from tiny_setup import placed_train_step

from mtgrasp_jax.evaluation.relations import match_detections
from mtgrasp_jax.geometry.boxes import pairwise_iou
from mtgrasp_jax.geometry.matching import greedy_one_to_one_match
from mtgrasp_jax.model.network import MultiTaskNet, build_model
from mtgrasp_jax.perception import dedup
from mtgrasp_jax.perception.dedup import NUM_GEOMETRY, candidate_pairs, pair_geometry, rescore
from mtgrasp_jax.training.step import init_state, shard_batch


def _random_boxes(rng, shape, lo=0.0, hi=200.0):
    xy = rng.uniform(lo, hi, shape + (2,))
    wh = rng.uniform(5.0, 80.0, shape + (2,))
    return np.concatenate([xy, xy + wh], axis=-1)


def test_pair_geometry_matches_a_loop_transcription():
    rng = np.random.default_rng(0)
    b, k, c = 2, 5, 4
    boxes = _random_boxes(rng, (b, k))
    boxes[0, 3] = boxes[0, 1] + [3.0, -2.0, 10.0, 4.0]  # an overlapping pair
    scores = rng.uniform(0, 1, (b, k))
    classes = rng.integers(1, c, (b, k))
    got = np.asarray(pair_geometry(jnp.asarray(boxes), jnp.asarray(scores),
                                   jnp.asarray(classes), c))
    assert got.shape == (b, k, k, NUM_GEOMETRY + 2 * c)
    for n in range(b):
        for i in range(k):
            for j in range(k):
                x1, y1, x2, y2 = boxes[n, i]
                u1, v1, u2, v2 = boxes[n, j]
                wi, hi, wj, hj = x2 - x1, y2 - y1, u2 - u1, v2 - v1
                inter = max(0.0, min(x2, u2) - max(x1, u1)) * max(0.0, min(y2, v2) - max(y1, v1))
                want = [inter / (wi * hi + wj * hj - inter), inter / (wi * hi), inter / (wj * hj),
                        ((u1 + u2) / 2 - (x1 + x2) / 2) / wi, ((v1 + v2) / 2 - (y1 + y2) / 2) / hi,
                        math.log(wj / wi), math.log(hj / hi), scores[n, i], scores[n, j],
                        float(classes[n, i] == classes[n, j])]
                want += list(np.eye(c)[classes[n, i]]) + list(np.eye(c)[classes[n, j]])
                np.testing.assert_allclose(got[n, i, j], want, rtol=1e-5, atol=1e-6)
    assert got[0, 1, 3, 0] > 0.3  # the overlapping pair has an IoU
    np.testing.assert_allclose(pair_geometry(boxes, scores, classes, c, xp=np), got,
                               rtol=1e-5, atol=1e-6)  # the NumPy form is the same


def test_the_jax_greedy_match_equals_the_evaluation_matching_on_random_scenes():
    rng = np.random.default_rng(1)
    b, d, m = 40, 7, 5
    gt = _random_boxes(rng, (b, m), hi=120.0)
    gt_cls = rng.integers(1, 4, (b, m))
    gt_valid = rng.uniform(size=(b, m)) < 0.8
    # Detections: jittered copies of GT boxes (some of another class) and random boxes.
    src = rng.integers(0, m, (b, d))
    det = gt[np.arange(b)[:, None], src] + rng.normal(0, 6, (b, d, 4))
    rand = rng.uniform(size=(b, d)) < 0.3
    det[rand] = _random_boxes(rng, (int(rand.sum()),), hi=120.0)
    det_cls = np.where(rng.uniform(size=(b, d)) < 0.8, gt_cls[np.arange(b)[:, None], src],
                       rng.integers(1, 4, (b, d)))
    det_valid = rng.uniform(size=(b, d)) < 0.85
    iou = pairwise_iou(jnp.asarray(det, jnp.float32), jnp.asarray(gt, jnp.float32),
                       jnp.asarray(det_valid), jnp.asarray(gt_valid), xp=jnp)
    got = np.asarray(jax.jit(functools.partial(greedy_one_to_one_match, xp=jnp))(
        iou, det_cls, gt_cls, det_valid, gt_valid))
    n_matched = 0
    for n in range(b):
        keep = np.nonzero(det_valid[n])[0]
        gidx = np.nonzero(gt_valid[n])[0]
        want = np.full(d, -1)
        ref = match_detections(det[n, keep], det_cls[n, keep], gt[n, gidx], gt_cls[n, gidx])
        want[keep] = np.where(ref >= 0, gidx[np.maximum(ref, 0)], -1)
        np.testing.assert_array_equal(got[n], want, err_msg=f"image {n}")
        n_matched += int((want >= 0).sum())
    assert 40 < n_matched < int(det_valid.sum()) - 40  # the scenes exercise both outcomes


def test_duplicate_targets_on_a_hand_made_scene():
    # GT: an L-shape (class 6) at 0..100 and a bar (class 1) at 200..260 x 200..230.
    gt = np.array([[[0.0, 0, 100, 100], [200, 200, 260, 230], [0, 0, 0, 0]]])
    gt_cls = np.array([[6, 1, 0]])
    gt_valid = np.array([[True, True, False]])
    det = np.array([[[2.0, 2, 98, 100],      # 0: the L (TP)
                     [201, 200, 260, 231],   # 1: the bar (TP)
                     [0, 0, 100, 40],        # 2: "bar" on the L's arm: IoU 0.4 with the L
                     [200, 195, 262, 235],   # 3: "disc" on the bar (IoU 0.73)
                     [0, 0, 100, 25],        # 4: "bar" on the arm, IoU 0.25 <= label_iou
                     [150, 150, 170, 170],   # 5: on nothing
                     [0, 0, 100, 100]]])     # 6: invalid slot
    det_cls = np.array([[6, 1, 1, 2, 1, 3, 6]])
    det_valid = np.array([[True] * 6 + [False]])
    labels, valid = dedup.duplicate_targets(det, det_cls, det_valid, gt, gt_cls, gt_valid)
    labels, valid = np.asarray(labels), np.asarray(valid)
    want = np.zeros((7, 7), bool)
    want[0, 2] = True   # the arm box duplicates the L
    want[1, 3] = True   # the disc duplicates the bar
    np.testing.assert_array_equal(labels[0], want)
    want_valid = np.triu(np.ones((7, 7), bool), 1)
    want_valid[:, 6] = False
    np.testing.assert_array_equal(valid[0], want_valid)
    # A higher label_iou drops the arm box (IoU 0.4), keeps the disc (0.73).
    labels, _ = dedup.duplicate_targets(det, det_cls, det_valid, gt, gt_cls, gt_valid,
                                      label_iou=0.5)
    assert not labels[0, 0, 2] and labels[0, 1, 3]


def test_rescore_and_duplicate_loss_hand_worked():
    scores = jnp.array([[0.9, 0.8, 0.6, 0.2]])
    valid = jnp.array([[True, True, True, False]])
    prob = jnp.zeros((1, 3, 3)).at[0, 0, 1].set(0.9).at[0, 0, 2].set(0.25)
    prob = prob.at[0, 1, 2].set(1.0)
    pv = candidate_pairs(valid[:, :3]).at[0, 1, 2].set(False)  # (1, 2) not a candidate
    new, order = rescore(scores, valid, prob, pv)
    np.testing.assert_allclose(np.asarray(new[0]), [0.9, 0.08, 0.45, 0.2], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(order[0]), [0, 2, 1, 3])
    # BCE over the valid pairs only: logits 0 (label 1) and 2 (label 0).
    logits = jnp.array([[[0.0, 0.0], [2.0, 5.0]]])
    labels = jnp.array([[[True, False], [False, True]]])
    pair_valid = jnp.array([[[True, False], [True, False]]])
    want = (math.log(2.0) + math.log1p(math.exp(2.0))) / 2
    got = float(dedup.duplicate_loss(logits, labels, pair_valid))
    assert abs(got - want) < 1e-6
    assert float(dedup.duplicate_loss(logits, labels, pair_valid & False)) == 0.0


def test_network_with_dedup_trains_the_head_and_predict_rescores_by_the_formula(tiny):
    tiny.model.dedup.enabled = True
    tiny.model.dedup.obj_dim = 16
    tiny.model.dedup.dims = (8,)
    tiny.model.dedup.score_threshold = 0.0   # random weights: every detection is a candidate
    model = build_model(tiny)
    state, tx = init_state(tiny, model)
    assert set(state.params["dedup_head"]) == {"obj", "fc0", "out"}
    g = tiny.model.roi.pool_size
    c4 = state.params["backbone"]["layer3"]["block_0"]["conv1"]["kernel"].shape[-1]
    assert state.params["dedup_head"]["obj"]["kernel"].shape == (g * g * c4, 16)
    n_cls = model.num_classes
    assert state.params["dedup_head"]["fc0"]["kernel"].shape == (
        2 * 16 + NUM_GEOMETRY + 2 * n_cls, 8)

    state, online, mesh, it = placed_train_step(tiny, model, state, tx, online_relations=True)
    before = jax.device_get(state.params["dedup_head"])
    for _ in range(2):
        state, m = online(state, shard_batch(next(it), mesh))
        m = jax.device_get(m)
        assert np.isfinite(m["dedup"]) and m["dedup"] > 0
    after = jax.device_get(state.params["dedup_head"])
    assert not np.array_equal(before["out"]["kernel"], after["out"]["kernel"])
    assert not np.array_equal(before["obj"]["kernel"], after["obj"]["kernel"])

    # predict on the initial weights (their duplicate logits are moderate): the first K
    # detections' scores follow s_j (1 - max_{i<j} sigmoid(l_ij)), a NumPy transcription.
    h, w = tiny.data.canvas
    img = np.random.default_rng(0).uniform(0, 255, (1, h, w, 3)).astype(np.float32)
    size = np.array([[h, w]], np.int32)
    state0, _ = init_state(tiny, model)
    variables = {"params": state0.params, "frozen": state0.frozen}

    def parts(m, images, image_size):
        feats = m.extract(images)
        rpn_logits, rpn_deltas = m.rpn(feats)
        props, prop_valid = m.propose(rpn_logits, rpn_deltas, image_size,
                                      m.cfg.rpn.pre_nms_test, m.cfg.rpn.post_nms_test)
        det, _, _ = m.objects.detect(feats, props, prop_valid, image_size,
                                     m.cfg.test.max_detections, m.cfg.test.score_threshold)
        logits, _ = m.dedup(feats, *det[:4])
        return det[:4], logits

    (boxes, classes, scores, valid), logits = jax.device_get(
        jax.jit(lambda v: model.apply(v, img, size, method=parts))(variables))
    on = jax.device_get(jax.jit(lambda v: model.apply(v, img, size,
                                                      method=MultiTaskNet.predict))(variables))
    n, k = int(valid.sum()), logits.shape[1]
    assert n > 2 and on["valid"].sum() == n
    want = scores[0].copy()
    for j in range(min(k, n)):
        worst = max([1 / (1 + math.exp(-logits[0, i, j])) for i in range(j)
                     if scores[0, i] > 0 and scores[0, j] > 0], default=0.0)
        want[j] = scores[0, j] * (1 - worst)
    assert np.any(want[:n] < scores[0, :n] - 1e-3)
    order = np.argsort(-want[:n], kind="stable")
    np.testing.assert_allclose(on["scores"][0, :n], want[order], rtol=1e-5)
    np.testing.assert_allclose(on["boxes"][0, :n], boxes[0, order], atol=1e-4)
    np.testing.assert_array_equal(on["classes"][0, :n], classes[0, order])


def test_onnx_dedup_head_matches_jax(tiny):
    from mtgrasp_jax import onnx_export as ox

    tiny.model.dedup.enabled = True
    tiny.model.dedup.obj_dim = 16
    tiny.model.dedup.dims = (8, 6)
    model = build_model(tiny)
    state, _ = init_state(tiny, model)
    variables = {"params": state.params, "frozen": state.frozen}
    assert ox.model_names(model) == (*ox.MODEL_NAMES, "dedup_head")
    protos = ox.build_models(model, variables)
    assert set(protos) == set(ox.model_names(model))
    diffs = ox.compare_with_onnxruntime(model, variables, {"dedup_head": protos["dedup_head"]})
    assert diffs["dedup_head"]["duplicate_logits"] < 1e-4, diffs
    feeds = ox.random_feeds(model, "dedup_head", np.random.default_rng(0), d=4)
    assert feeds["pair_geometry"].shape == (6, NUM_GEOMETRY + 2 * model.num_classes)
    want = ox.jax_reference(model, variables, "dedup_head", feeds)["duplicate_logits"]
    assert want.shape == (6,) and np.ptp(want) > 0   # the pairs get different logits
    meta = ox.metadata(tiny, model, protos, ["bg"] * model.num_classes)
    assert meta["dedup"] == {"enabled": True, "max_detections": 10, "score_threshold": 0.3,
                             "num_geometry": NUM_GEOMETRY}
    assert "dedup_head" in meta["models"]
