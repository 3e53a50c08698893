"""``roi.cls_loss = "sigmoid"``: one-vs-rest class scores for the object head.

* ``targets.roi_targets(..., num_classes=C)``: the per-class labels and box targets against a
  RoI-by-RoI NumPy transcription on random proposals and GT, and a hand-worked pair of objects
  that share a box;
* ``losses.rcnn_loss(..., sigmoid=True)`` against a NumPy sigmoid cross-entropy and smooth-L1;
* ``network.class_probabilities`` and the option's check;
* the network: the class biases start at the prior, two train steps train the head, and one RoI
  whose logits say two classes gives two detections (a softmax cannot);
* the ONNX export refuses the option.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_setup import placed_train_step

from mtgrasp_jax.geometry.boxes import encode
from mtgrasp_jax.losses import rcnn_loss
from mtgrasp_jax.model.network import MultiTaskNet, class_probabilities, sigmoid_classes
from mtgrasp_jax.targets import roi_targets
from mtgrasp_jax.training.step import build_model, init_state, shard_batch

STDS = (0.1, 0.1, 0.2, 0.2)


def _iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def _random_boxes(rng, n, size=100.0):
    xy = rng.uniform(0, size * 0.6, (n, 2))
    wh = rng.uniform(10, size * 0.4, (n, 2))
    return np.concatenate([xy, xy + wh], axis=1).astype(np.float32)


def test_per_class_roi_targets_match_a_per_roi_reference():
    rng = np.random.default_rng(3)
    b, p, m, c = 3, 60, 5, 4
    gt = np.stack([_random_boxes(rng, m) for _ in range(b)])
    gt[:, 1] = gt[:, 0] + rng.uniform(-3, 3, (b, 4))      # two objects that share a box
    # Proposals near the GT boxes (so that many overlap two objects) and random ones.
    near = gt[:, rng.integers(0, m, p // 2)] + rng.normal(0, 6, (b, p // 2, 4))
    props = np.concatenate([near, np.stack([_random_boxes(rng, p - p // 2)
                                            for _ in range(b)])], axis=1).astype(np.float32)
    props[..., 2:] = np.maximum(props[..., 2:], props[..., :2] + 2)
    classes = rng.integers(1, c, (b, m)).astype(np.int32)   # few classes: shared ones
    classes[:, 1] = classes[:, 0] % (c - 1) + 1            # ... of different classes
    gt_valid = rng.uniform(size=(b, m)) < 0.85
    gt_valid[:, :2] = True
    prop_valid = rng.uniform(size=(b, p)) < 0.9
    out = roi_targets(jax.random.PRNGKey(0), props, prop_valid, gt, classes, gt_valid,
                      num_samples=32, fg_fraction=0.5, bg_iou_lo=0.0, stds=STDS, num_classes=c)
    out = {k: np.asarray(v) for k, v in out.items()}
    cand = np.concatenate([props, gt], axis=1)
    n_multi = 0
    for i in range(b):
        for r in range(32):
            roi = out["rois"][i, r]
            np.testing.assert_array_equal(roi, cand[i, out["source"][i, r]])
            want_lab = np.zeros(c, bool)
            want_box = np.zeros((c, 4), np.float32)
            if out["is_fg"][i, r]:
                for k in range(1, c):
                    ious = [(_iou(roi, gt[i, j]), j) for j in range(m)
                            if gt_valid[i, j] and classes[i, j] == k]
                    if ious and max(ious)[0] >= 0.5:
                        want_lab[k] = True
                        j = max(ious, key=lambda t: t[0])[1]
                        want_box[k] = encode(gt[i, j][None], roi[None], STDS)[0]
                assert want_lab[out["labels"][i, r]]        # the matched class is one of them
                np.testing.assert_allclose(want_box[out["labels"][i, r]],
                                           out["box_targets"][i, r], rtol=1e-5, atol=1e-5)
            n_multi += want_lab.sum() > 1
            np.testing.assert_array_equal(out["class_labels"][i, r], want_lab)
            np.testing.assert_allclose(out["class_box_targets"][i, r], want_box,
                                       rtol=1e-4, atol=1e-4)
    assert out["is_fg"].sum() > 20 and n_multi > 0        # the draw exercises both cases
    # Without num_classes the targets are those of before (no per-class fields).
    plain = roi_targets(jax.random.PRNGKey(0), props, prop_valid, gt, classes, gt_valid,
                        num_samples=32, fg_fraction=0.5, stds=STDS)
    assert "class_labels" not in plain
    np.testing.assert_array_equal(np.asarray(plain["labels"]), out["labels"])


def test_two_objects_sharing_a_box_both_label_the_roi():
    # A bar lying diagonally across a disc: their boxes have IoU 0.81; a third object far away.
    gt = np.array([[[10, 10, 50, 50], [12, 12, 48, 52], [70, 70, 95, 95]]], np.float32)
    classes = np.array([[1, 2, 3]], np.int32)
    props = np.array([[[11, 11, 49, 51], [60, 5, 90, 30]]], np.float32)
    out = roi_targets(jax.random.PRNGKey(1), props, np.ones((1, 2), bool), gt, classes,
                      np.ones((1, 3), bool), num_samples=8, fg_fraction=0.5, stds=STDS,
                      num_classes=4)
    src = np.asarray(out["source"][0])
    lab = np.asarray(out["class_labels"][0])
    fg = np.asarray(out["is_fg"][0])
    for r in range(8):
        if not fg[r]:
            assert not lab[r].any()
            continue
        # candidates: 0, 1 proposals; 2, 3, 4 the GT boxes themselves
        want = {0: [1, 2], 2: [1, 2], 3: [1, 2], 4: [3]}[int(src[r])]
        assert sorted(np.flatnonzero(lab[r]).tolist()) == want
    assert set(src[fg].tolist()) == {0, 2, 3, 4}


def test_sigmoid_rcnn_loss_matches_numpy():
    rng = np.random.default_rng(5)
    b, r, c = 2, 6, 4
    logits = rng.normal(0, 2, (b, r, c)).astype(np.float32)
    deltas = rng.normal(0, 1, (b, r, c, 4)).astype(np.float32)
    valid = rng.uniform(size=(b, r)) < 0.8
    fg = valid & (rng.uniform(size=(b, r)) < 0.6)
    lab = np.zeros((b, r, c), bool)
    lab[..., 1:] = fg[..., None] & (rng.uniform(size=(b, r, c - 1)) < 0.5)
    box_t = np.where(lab[..., None], rng.normal(0, 1, (b, r, c, 4)), 0).astype(np.float32)
    targets = dict(labels=np.zeros((b, r), np.int32), roi_valid=valid, is_fg=fg,
                   box_targets=np.zeros((b, r, 4), np.float32), class_labels=lab,
                   class_box_targets=box_t)
    cls, box = rcnn_loss(jnp.asarray(logits), jnp.asarray(deltas), targets, beta=1.0,
                         sigmoid=True)
    x = logits[..., 1:].astype(np.float64)
    y = lab[..., 1:]
    p = 1 / (1 + np.exp(-x))
    bce = -(y * np.log(p) + (1 - y) * np.log(1 - p))
    n = valid.sum()
    np.testing.assert_allclose(float(cls), bce[valid].sum() / n, rtol=1e-5)
    d = np.abs(deltas[..., 1:, :] - box_t[..., 1:, :])
    sl1 = np.where(d < 1, 0.5 * d * d, d - 0.5).sum(-1)
    np.testing.assert_allclose(float(box), sl1[y & valid[..., None]].sum() / n, rtol=1e-5)


def test_class_probabilities_and_the_option_check(tiny):
    logits = jnp.asarray(np.random.default_rng(0).normal(0, 3, (2, 5, 4)), jnp.float32)
    soft = np.asarray(class_probabilities(logits, tiny.model))
    np.testing.assert_allclose(soft.sum(-1), 1.0, rtol=1e-5)
    assert not sigmoid_classes(tiny.model)
    tiny.model.roi.cls_loss = "sigmoid"
    assert sigmoid_classes(tiny.model)
    sig = np.asarray(class_probabilities(logits, tiny.model))
    x = np.asarray(logits, np.float64)
    np.testing.assert_allclose(sig[..., 1:], 1 / (1 + np.exp(-x[..., 1:])), rtol=1e-5)
    np.testing.assert_allclose(sig[..., 0], 1 - sig[..., 1:].max(-1), rtol=1e-5, atol=1e-6)
    tiny.model.roi.cls_loss = "focal"
    with pytest.raises(ValueError, match="roi.cls_loss must be one of .*'focal'"):
        class_probabilities(logits, tiny.model)


@pytest.fixture()
def sigmoid(tiny):
    tiny.model.roi.cls_loss = "sigmoid"
    tiny.model.roi.sigmoid_prior = 0.02
    return tiny


def test_sigmoid_head_trains_and_one_roi_gives_two_classes(sigmoid):
    model = build_model(sigmoid)
    state, tx = init_state(sigmoid, model)
    bias = np.asarray(state.params["object_head"]["cls"]["bias"])
    np.testing.assert_allclose(bias, math.log(0.02 / 0.98), rtol=1e-6)
    state, step, mesh, it = placed_train_step(sigmoid, model, state, tx)
    before = np.asarray(jax.device_get(state.params["object_head"]["cls"]["kernel"]))
    for _ in range(2):
        state, metrics = step(state, shard_batch(next(it), mesh))
        assert np.isfinite(float(metrics["rcnn_cls"])) and float(metrics["rcnn_cls"]) > 0
        assert np.isfinite(float(metrics["rcnn_box"]))
    after = np.asarray(jax.device_get(state.params["object_head"]["cls"]["kernel"]))
    assert not np.array_equal(before, after)

    v = {"params": jax.device_get(state.params), "frozen": jax.device_get(state.frozen)}
    k = model.num_classes
    # One RoI whose logits say classes 1 and 2 (sigmoid 0.88 each), a second one class 3.
    rois = jnp.asarray([[[10, 10, 50, 50], [60, 60, 90, 90]]], jnp.float32)
    logits = np.full((1, 2, k), -6.0, np.float32)
    logits[0, 0, 1] = logits[0, 0, 2] = 2.0
    logits[0, 1, 3] = 1.0
    deltas = jnp.zeros((1, 2, k, 4), jnp.float32)
    size = jnp.asarray([[96, 96]], jnp.int32)

    def dets(cfg):
        return build_model(cfg).apply(v, rois, jnp.ones((1, 2), bool), jnp.asarray(logits),
                                      deltas, size, 4, 0.5, method=MultiTaskNet._detections)

    boxes, classes, scores, valid, idx = (np.asarray(a) for a in dets(sigmoid))
    assert valid.tolist() == [[True, True, True, False]]
    assert sorted(classes[0, :2].tolist()) == [1, 2] and classes[0, 2] == 3   # by score
    assert idx[0, :3].tolist() == [0, 0, 1]
    np.testing.assert_allclose(scores[0, :3], [1 / (1 + math.exp(-2))] * 2
                               + [1 / (1 + math.exp(-1))], rtol=1e-5)
    np.testing.assert_allclose(boxes[0, 0], [10, 10, 50, 50], atol=1e-4)
    sigmoid.model.roi.cls_loss = "softmax"              # the same logits, one softmax
    _, classes, _, valid, _ = (np.asarray(a) for a in dets(sigmoid))
    assert valid.sum() == 1 and classes[0, 0] == 3      # exp(1) / (exp(1) + 6 exp(-6)) > 0.5

    pred = jax.jit(lambda v, x, s: model.apply(v, x, s, method=MultiTaskNet.predict))(
        v, np.zeros((1, 96, 96, 3), np.float32), np.array([[96, 96]], np.int32))
    assert np.all(np.isfinite(np.asarray(pred["scores"])))


def test_onnx_export_refuses_sigmoid_classes(sigmoid, tmp_path):
    from mtgrasp_jax.onnx_export import export_onnx

    with pytest.raises(ValueError, match="roi.cls_loss = \"sigmoid\" .* is not in the ONNX"):
        export_onnx(sigmoid, build_model(sigmoid), None, tmp_path / "onnx")
    assert not (tmp_path / "onnx").exists()
