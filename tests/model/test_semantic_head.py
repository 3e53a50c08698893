"""``model.semantic``: the semantic head, its targets and loss, and its probabilities as
features.

* ``targets.semantic_targets`` against a per-cell NumPy transcription on random masks,
  random stacking orders and random image sizes, and one hand-worked scene;
* ``losses.semantic_loss`` against a NumPy cross-entropy;
* ``ResNetC4(return_c3=True)``: the same C4, and layer2's output;
* the network: a train step trains the head with a finite "semantic" term; the features the
  heads see are C4 with the cell means of the head's softmax appended; ``predict`` works;
  the errors (no masks in the batch, ``return_semantic`` without the option, ONNX).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_setup import assert_steps_train_head, placed_train_step

from mtgrasp_jax.labels import CHILD, NONE, PARENT
from mtgrasp_jax.losses import semantic_loss
from mtgrasp_jax.model.network import MultiTaskNet, feature_channels
from mtgrasp_jax.model.resnet import ResNetC4
from mtgrasp_jax.targets import semantic_targets
from mtgrasp_jax.training.step import build_model, init_state


def _targets_reference(packed, classes, valid, rel, image_size, stride):
    """Cell by cell: the objects holding the read pixel, minus those under another of them."""
    b, hh, ww = packed.shape
    m = classes.shape[1]
    o = stride // 2
    labels = np.zeros((b, hh // stride, ww // stride), np.int64)
    ok = np.zeros(labels.shape, bool)
    for i in range(b):
        for y in range(hh // stride):
            for x in range(ww // stride):
                py, px = o + stride * y, o + stride * x
                ok[i, y, x] = py < image_size[i, 0] and px < image_size[i, 1]
                holders = [k for k in range(m) if valid[i, k] and (packed[i, py, px] >> k) & 1]
                seen = [k for k in holders
                        if not any(rel[i, k, j] == PARENT for j in holders if j != k)]
                if seen:
                    labels[i, y, x] = classes[i, max(seen)]
    return labels, ok


def test_semantic_targets_match_a_per_cell_reference_on_random_scenes():
    rng = np.random.default_rng(0)
    b, m, hw, stride = 3, 5, 64, 8
    packed = np.zeros((b, hw, hw), np.uint16)
    rel = np.full((b, m, m), NONE, np.int32)
    for i in range(b):
        for k in range(m):
            y, x = rng.integers(0, hw - 8, 2)
            h, w = rng.integers(8, 40, 2)
            packed[i, y:y + h, x:x + w] |= np.uint16(1 << k)
        order = rng.permutation(m)             # order[0] at the bottom
        for a in range(m):
            for c in range(a + 1, m):
                lo, hi = order[a], order[c]
                rel[i, lo, hi], rel[i, hi, lo] = PARENT, CHILD
    classes = rng.integers(1, 9, (b, m)).astype(np.int32)
    valid = rng.uniform(size=(b, m)) < 0.8
    image_size = np.array([[64, 64], [40, 64], [64, 23]], np.int32)
    got, ok = semantic_targets(jnp.asarray(packed), jnp.asarray(classes), jnp.asarray(valid),
                               jnp.asarray(rel), jnp.asarray(image_size), stride)
    want, want_ok = _targets_reference(packed, classes, valid, rel, image_size, stride)
    np.testing.assert_array_equal(np.asarray(got), want)
    np.testing.assert_array_equal(np.asarray(ok), want_ok)
    assert (want > 0).mean() > 0.2 and len(np.unique(want)) > 3


def test_semantic_targets_hand_worked():
    # 16 x 16 canvas, stride 4 (read columns 2, 6, 10, 14): object 0 (class 3) fills columns
    # 0-11, object 1 (class 5) columns 4-15 and lies under object 0, so columns 6 and 10 (the
    # overlap) read class 3; the image is 13 pixels wide, so column 14 is padding.
    packed = np.zeros((1, 16, 16), np.uint16)
    packed[0, :, 0:12] |= 1          # object 0: columns 0-11
    packed[0, :, 4:16] |= 2          # object 1: columns 4-15
    rel = np.full((1, 2, 2), NONE, np.int32)
    rel[0, 1, 0], rel[0, 0, 1] = PARENT, CHILD       # 1 under 0: 0 is seen in the overlap
    got, ok = semantic_targets(jnp.asarray(packed), jnp.array([[3, 5]]), jnp.ones((1, 2), bool),
                               jnp.asarray(rel), jnp.array([[16, 13]]), 4)
    np.testing.assert_array_equal(np.asarray(got)[0], np.tile([3, 3, 3, 5], (4, 1)))
    np.testing.assert_array_equal(np.asarray(ok)[0], np.tile([True, True, True, False], (4, 1)))
    # The other order: 0 under 1, so 1 is seen in columns 4-11.
    got2, _ = semantic_targets(jnp.asarray(packed), jnp.array([[3, 5]]), jnp.ones((1, 2), bool),
                               jnp.asarray(rel.transpose(0, 2, 1)), jnp.array([[16, 16]]), 4)
    np.testing.assert_array_equal(np.asarray(got2)[0], np.tile([3, 5, 5, 5], (4, 1)))


def test_semantic_loss_is_the_mean_cross_entropy_of_the_valid_cells():
    rng = np.random.default_rng(2)
    logits = rng.normal(size=(2, 3, 4, 6)).astype(np.float32)
    labels = rng.integers(0, 6, (2, 3, 4))
    valid = rng.uniform(size=(2, 3, 4)) < 0.6
    z = logits - logits.max(-1, keepdims=True)
    logp = z - np.log(np.exp(z).sum(-1, keepdims=True))
    ce = -np.take_along_axis(logp, labels[..., None], -1)[..., 0]
    got = float(semantic_loss(jnp.asarray(logits), jnp.asarray(labels), jnp.asarray(valid)))
    np.testing.assert_allclose(got, ce[valid].mean(), rtol=1e-5)
    assert float(semantic_loss(jnp.asarray(logits), jnp.asarray(labels),
                               jnp.zeros_like(jnp.asarray(valid)))) == 0.0


def test_resnet_returns_layer2_with_the_same_c4():
    net = ResNetC4(depth="tiny", style="torchvision", norm="group", frozen_stages=())
    x = jnp.asarray(np.random.default_rng(3).normal(size=(1, 64, 64, 3)), jnp.float32)
    v = net.init(jax.random.PRNGKey(0), x)
    c4 = net.apply(v, x)
    c4b, stem, c3 = net.apply(v, x, return_stem=True, return_c3=True)
    np.testing.assert_array_equal(np.asarray(c4), np.asarray(c4b))
    assert c3.shape == (1, 8, 8, 32) and stem.shape == (1, 16, 16, 16) and c4.shape[1] == 4


@pytest.fixture()
def semantic(tiny):
    tiny.data.object_masks = True
    tiny.model.semantic.enabled = True
    tiny.model.semantic.widths = (8,)
    return tiny


def test_semantic_head_trains_and_feeds_its_probabilities_to_the_heads(semantic):
    model = build_model(semantic)
    state, tx = init_state(semantic, model)
    k = model.num_classes
    c4 = 32                                       # base width 8: C4 = 4 x 8
    assert feature_channels(semantic.model, k) == c4 + k
    assert state.params["semantic_head"]["logits"]["kernel"].shape == (1, 1, 8, k)
    # layer2 (16 channels) + C4 into the first conv; the RPN reads C4 + the probabilities.
    assert state.params["semantic_head"]["conv0"]["kernel"].shape == (3, 3, 16 + c4, 8)
    assert state.params["rpn"]["conv"]["kernel"].shape[2] == c4 + k
    state, step, mesh, it = placed_train_step(semantic, model, state, tx)
    state = assert_steps_train_head(step, state, it, mesh, "semantic", "semantic_head")

    v = {"params": jax.device_get(state.params), "frozen": jax.device_get(state.frozen)}
    h, w = semantic.data.canvas
    img = np.random.default_rng(0).uniform(0, 255, (1, h, w, 3)).astype(np.float32)

    def both(m, x):
        return m.extract(x), m.extract(x, return_semantic=True)

    feats, (feats2, logits) = jax.jit(lambda v, x: model.apply(v, x, method=both))(v, img)
    feats, feats2, logits = (np.asarray(a) for a in (feats, feats2, logits))
    np.testing.assert_array_equal(feats, feats2)
    assert logits.shape == (1, h // 8, w // 8, k) and feats.shape == (1, h // 16, w // 16, c4 + k)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    want = p.reshape(1, h // 16, 2, w // 16, 2, k).mean(axis=(2, 4))
    np.testing.assert_allclose(feats[..., c4:], want, rtol=1e-5, atol=1e-6)

    pred = jax.jit(lambda v, x, s: model.apply(v, x, s, method=MultiTaskNet.predict))(
        v, img, np.array([[h, w]], np.int32))
    assert np.all(np.isfinite(np.asarray(pred["scores"])))
    assert np.all(np.isfinite(np.asarray(pred["relations"])))


def test_semantic_head_errors(semantic, tmp_path):
    from mtgrasp_jax.onnx_export import export_onnx

    with pytest.raises(ValueError, match="model.semantic .the semantic head. is not in the ONNX"):
        export_onnx(semantic, build_model(semantic), None, tmp_path / "onnx")
    assert not (tmp_path / "onnx").exists()
    semantic.data.object_masks = False
    with pytest.raises(ValueError, match="model.semantic.enabled needs .* data.object_masks"):
        init_state(semantic)
    semantic.model.semantic.enabled = False
    model = build_model(semantic)
    with pytest.raises(ValueError, match="return_semantic needs model.semantic.enabled"):
        model.init(jax.random.PRNGKey(0), jnp.zeros((1, 96, 96, 3)), return_semantic=True,
                   method=MultiTaskNet.extract)


def test_semantic_head_without_feed_leaves_the_features_c4(semantic):
    semantic.model.semantic.feed = False
    model = build_model(semantic)
    state, _ = init_state(semantic, model)
    assert feature_channels(semantic.model, model.num_classes) == 32
    assert state.params["rpn"]["conv"]["kernel"].shape[2] == 32
    assert "semantic_head" in state.params
