"""``model.backbone.feature_stride = 8``: layer3 keeps layer2's resolution.

* the backbone: same variables as at stride 16, output H/8 (``feature_size`` agrees for odd and
  even sides, both stem pools), and layer3's stride-1 block computed by hand from layer2's output
  with the same kernels (a NumPy transcription of conv + GroupNorm + ReLU + residual);
* the network: anchors on 8-pixel cells, RoIAlign at scale 1/8, a train step and ``predict``;
* anything but 16 or 8 is refused with the key's name.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_setup import placed_train_step

from mtgrasp_jax.model.network import MultiTaskNet
from mtgrasp_jax.model.resnet import ResNetC4, feature_size, groupnorm_groups, layer_strides
from mtgrasp_jax.ops.roi_align import roi_align_per_image
from mtgrasp_jax.training.step import LOSS_TERMS, build_model, init_state, shard_batch

KEY = jax.random.key(0)


def _random(tree, seed):
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda a: jnp.asarray(rng.normal(0, 0.3, a.shape), a.dtype), tree)


@pytest.mark.parametrize("n", [33, 64, 95, 100])
@pytest.mark.parametrize("pool", ["pytorch", "caffe"])
def test_stride8_feature_size_and_variables(n, pool):
    x = jnp.zeros((1, n, 48, 3))
    m8 = ResNetC4("tiny", stem_pool=pool, norm="group", feature_stride=8)
    m16 = ResNetC4("tiny", stem_pool=pool, norm="group")
    v8, v16 = jax.eval_shape(m8.init, KEY, x), jax.eval_shape(m16.init, KEY, x)
    shapes = lambda v: jax.tree.map(lambda a: a.shape, v)  # noqa: E731
    assert shapes(v8) == shapes(v16)  # a stride-16 checkpoint's tree loads as is
    out = jax.eval_shape(m8.apply, v8, x)
    assert out.shape[1:3] == (feature_size(n, pool, 8), feature_size(48, pool, 8))
    assert feature_size(n, pool, 8) == (feature_size(n, pool, 16) - 1) * 2 + 1 or (
        feature_size(n, pool, 8) == feature_size(n, pool, 16) * 2)
    if n % 16 == 0:
        assert out.shape[1] == n // 8


def _conv_nhwc(x, k, stride):
    """Direct NumPy 'same' convolution (pad k//2) of x (H, W, Ci) with k (kh, kw, Ci, Co)."""
    kh, kw, _, co = k.shape
    p = kh // 2
    xp = np.pad(x, ((p, p), (p, p), (0, 0)))
    h = (x.shape[0] + 2 * p - kh) // stride + 1
    w = (x.shape[1] + 2 * p - kw) // stride + 1
    out = np.zeros((h, w, co))
    for i in range(h):
        for j in range(w):
            patch = xp[i * stride:i * stride + kh, j * stride:j * stride + kw]
            out[i, j] = np.tensordot(patch, k, axes=([0, 1, 2], [0, 1, 2]))
    return out


def _group_norm(x, scale, bias, eps=1e-6):
    c = x.shape[-1]
    g = groupnorm_groups(c)
    xr = x.reshape(x.shape[0], x.shape[1], g, c // g)
    mu = xr.mean(axis=(0, 1, 3), keepdims=True)
    var = xr.var(axis=(0, 1, 3), keepdims=True)
    return ((xr - mu) / np.sqrt(var + eps)).reshape(x.shape) * scale + bias


def test_stride8_layer3_is_a_stride1_basic_block():
    """Layer3's output = the basic block written out in NumPy at stride 1 on layer2's output."""
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (1, 64, 48, 3)), jnp.float32)
    m8 = ResNetC4("tiny", norm="group", feature_stride=8)
    v = _random(m8.init(KEY, x), 1)
    out, inter = m8.apply(v, x, capture_intermediates=True)
    l2 = np.asarray(inter["intermediates"]["layer2"]["__call__"][0][0], np.float64)
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), v["params"]["layer3"]["block_0"])
    gn = lambda y, name: _group_norm(y, p[name]["gn"]["scale"], p[name]["gn"]["bias"])  # noqa: E731
    y = np.maximum(gn(_conv_nhwc(l2, p["conv1"]["kernel"], 1), "bn1"), 0)
    y = gn(_conv_nhwc(y, p["conv2"]["kernel"], 1), "bn2")
    sc = gn(_conv_nhwc(l2, p["downsample_conv"]["kernel"], 1), "downsample_bn")
    want = np.maximum(y + sc, 0)
    assert out.shape[1:3] == (8, 6) and want.shape == out.shape[1:]
    np.testing.assert_allclose(np.asarray(out[0]), want, rtol=1e-3, atol=1e-3)


def test_other_strides_are_refused():
    with pytest.raises(ValueError, match="feature_stride: expected 16 or 8, got 4"):
        layer_strides(4)


def test_stride8_network_anchors_pooling_train_step_and_predict(tiny):
    tiny.model.backbone.feature_stride = 8
    model = build_model(tiny)
    hc, wc = tiny.data.canvas
    a = len(tiny.model.rpn.scales) * len(tiny.model.rpn.ratios)
    anchors = model.anchors()
    assert anchors.shape == ((hc // 8) * (wc // 8) * a, 4)
    centres = (anchors[:, :2] + anchors[:, 2:]) / 2
    np.testing.assert_allclose(centres[:a], 4.0, atol=0.5)  # cell (0, 0): centre (4, 4)
    np.testing.assert_allclose(centres[a], (12.0, 4.0), atol=0.5)  # cell (0, 1)

    state, tx = init_state(tiny, model)
    variables = {"params": state.params, "frozen": state.frozen}
    img = np.random.default_rng(0).uniform(0, 255, (1, hc, wc, 3)).astype(np.float32)
    feats = model.apply(variables, img, method=MultiTaskNet.extract)
    assert feats.shape[1:3] == (hc // 8, wc // 8)
    boxes = jnp.asarray([[[8.0, 10.0, 60.0, 50.0], [30.0, 5.0, 90.0, 80.0]]])
    pooled = model.apply(variables, feats, boxes, method=MultiTaskNet.pool)
    g = tiny.model.roi.pool_size
    want = roi_align_per_image(feats, boxes, output_size=g, spatial_scale=1 / 8,
                               sampling_ratio=tiny.model.roi.sampling_ratio,
                               aligned=tiny.model.roi.aligned)
    np.testing.assert_allclose(np.asarray(pooled), np.asarray(want).reshape(pooled.shape),
                               rtol=1e-5, atol=1e-5)

    state, step, mesh, it = placed_train_step(tiny, model, state, tx)
    for _ in range(2):
        state, metrics = step(state, shard_batch(next(it), mesh))
        m = jax.device_get(metrics)
        for k in ("loss", *LOSS_TERMS):
            assert np.isfinite(m[k]), k
    out = jax.jit(lambda v, x, s: model.apply(v, x, s, method=MultiTaskNet.predict))(
        {"params": state.params, "frozen": state.frozen}, img, np.array([[hc, wc]], np.int32))
    assert np.all(np.isfinite(np.asarray(out["scores"])))
