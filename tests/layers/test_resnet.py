"""ResNet C4 backbone / conv5 head: shapes, variable layout, frozen BN, frozen stages, strides,
max pool semantics, input normalisation. (Numerical agreement with a NumPy ResNet on converted
weights is in test_weights.py.)"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.layers.image import normalise_image, pixel_normalisation
from mtgrasp_jax.layers.resnet import (
    FrozenBatchNorm,
    ResNetC4,
    ResNetConv5Head,
    feature_size,
    max_pool_3x3_s2,
    out_channels,
)

KEY = jax.random.key(0)


def _shapes(tree):
    return jax.tree.map(lambda a: tuple(a.shape), tree)


def random_variables(model, *args, seed=0):
    """Variables of ``model`` filled with NumPy noise (jax.random in a jitted init costs seconds
    of XLA:CPU compile per kernel shape); BN statistics stay the identity."""
    shapes = jax.eval_shape(model.init, KEY, *args)
    rng = np.random.default_rng(seed)

    def fill(a):
        fan_in = int(np.prod(a.shape[:-1]))
        return jnp.asarray(rng.standard_normal(a.shape) * np.sqrt(2.0 / fan_in), a.dtype)

    return {
        "params": jax.tree.map(fill, shapes["params"]),
        "frozen": jax.tree_util.tree_map_with_path(
            lambda p, a: jnp.full(a.shape, 1.0 if p[-1].key in ("scale", "var") else 0.0),
            shapes["frozen"],
        ),
    }


@pytest.mark.parametrize(
    "depth,c4,c5", [(101, 1024, 2048), (50, 1024, 2048), (18, 256, 512), ("tiny", 64, 128)]
)
def test_output_channels_and_stride(depth, c4, c5):
    assert out_channels(depth) == (c4, c5)
    m = ResNetC4(depth)
    x = jnp.zeros((2, 96, 128, 3))
    v = jax.eval_shape(m.init, KEY, x)
    assert jax.eval_shape(m.apply, v, x).shape == (2, 6, 8, c4)
    assert sorted(v) == ["frozen", "params"]
    assert sorted(v["params"]) == ["layer1", "layer2", "layer3", "stem"]
    h = ResNetConv5Head(depth)
    r = jnp.zeros((5, 7, 7, c4))
    vh = jax.eval_shape(h.init, KEY, r)
    assert list(vh["params"]) == ["layer4"]
    assert jax.eval_shape(h.apply, vh, r).shape == (5, 7, 7, c5)


def test_block_counts_and_names():
    v = jax.eval_shape(ResNetC4(101).init, KEY, jnp.zeros((1, 32, 32, 3)))
    p = v["params"]
    assert [len(p[f"layer{i}"]) for i in (1, 2, 3)] == [3, 4, 23]
    assert sorted(p["layer1"]["block_0"]) == ["conv1", "conv2", "conv3", "downsample_conv"]
    assert sorted(p["layer1"]["block_1"]) == ["conv1", "conv2", "conv3"]
    assert sorted(v["frozen"]["layer2"]["block_0"]) == ["bn1", "bn2", "bn3", "downsample_bn"]
    assert _shapes(p["stem"]) == {"conv1": {"kernel": (7, 7, 3, 64)}}
    assert p["layer3"]["block_0"]["conv2"]["kernel"].shape == (3, 3, 256, 256)
    # params hold only conv kernels; every BN lives in "frozen".
    assert {path[-1].key for path, _ in jax.tree_util.tree_leaves_with_path(p)} == {"kernel"}
    leaves = {path[-1].key for path, _ in jax.tree_util.tree_leaves_with_path(v["frozen"])}
    assert leaves == {"scale", "bias", "mean", "var"}
    v18 = jax.eval_shape(ResNetC4(18).init, KEY, jnp.zeros((1, 32, 32, 3)))
    assert sorted(v18["params"]["layer1"]["block_0"]) == ["conv1", "conv2"]  # no projection
    assert "downsample_conv" in v18["params"]["layer2"]["block_0"]


@pytest.mark.parametrize("n", [33, 64, 95, 100, 601])
@pytest.mark.parametrize("pool", ["pytorch", "caffe"])
def test_feature_size_matches_the_model(n, pool):
    m = ResNetC4("tiny", stem_pool=pool)
    x = jnp.zeros((1, n, 40, 3))
    out = jax.eval_shape(m.apply, jax.eval_shape(m.init, KEY, x), x)
    assert out.shape[1:3] == (feature_size(n, pool), feature_size(40, pool))


def test_frozen_bn_identity_init_and_formula():
    x = jax.random.normal(KEY, (2, 3, 4, 5))
    bn = FrozenBatchNorm()
    v = bn.init(KEY, x)
    assert list(v) == ["frozen"]
    f = v["frozen"]
    np.testing.assert_array_equal(f["scale"], 1)
    np.testing.assert_array_equal(f["bias"], 0)
    np.testing.assert_array_equal(f["mean"], 0)
    np.testing.assert_array_equal(f["var"], 1)
    np.testing.assert_allclose(bn.apply(v, x), x / np.sqrt(1 + 1e-5), rtol=1e-6)
    rng = np.random.default_rng(0)
    st = {k: rng.uniform(0.5, 2, 5).astype(np.float32) for k in ("scale", "bias", "mean", "var")}
    y = bn.apply({"frozen": st}, x)
    want = (np.asarray(x) - st["mean"]) / np.sqrt(st["var"] + 1e-5) * st["scale"] + st["bias"]
    np.testing.assert_allclose(y, want, rtol=1e-5, atol=1e-5)


def _grad_norms(frozen_stages):
    m = ResNetC4("tiny", frozen_stages=frozen_stages)
    x = jax.random.normal(KEY, (1, 32, 32, 3))
    v = random_variables(m, x)

    def loss(params):
        return jnp.sum(m.apply({"params": params, "frozen": v["frozen"]}, x) ** 2)

    g = jax.jit(jax.grad(loss))(v["params"])
    return {k: float(sum(jnp.sum(jnp.abs(a)) for a in jax.tree.leaves(g[k]))) for k in g}


def test_frozen_stages_get_zero_gradient():
    g = _grad_norms(("stem", "layer1"))
    assert g["stem"] == 0.0 and g["layer1"] == 0.0
    assert g["layer2"] > 0 and g["layer3"] > 0
    g0 = _grad_norms(())
    assert all(g0[k] > 0 for k in ("stem", "layer1", "layer2", "layer3"))


def test_frozen_stages_must_be_a_prefix():
    with pytest.raises(ValueError, match="prefix"):
        ResNetC4("tiny", frozen_stages=("layer1",)).init(KEY, jnp.zeros((1, 32, 32, 3)))


@pytest.mark.parametrize("style,first", [("caffe", (8, 8)), ("torchvision", (16, 16))])
def test_stride_placement(style, first):
    """caffe: layer2's first 1x1 already has stride 2; torchvision: stride on the 3x3."""
    m = ResNetC4(50, style=style, stage_sizes=(1, 1, 1), base_width=8)
    x = jnp.zeros((1, 64, 64, 3))
    v = jax.eval_shape(m.init, KEY, x)
    _, st = jax.eval_shape(
        lambda v, x: m.apply(
            v, x, capture_intermediates=lambda mdl, _: isinstance(mdl, nn.Conv), mutable=True
        ),
        v,
        x,
    )
    blk = st["intermediates"]["layer2"]["block_0"]
    assert blk["conv1"]["__call__"][0].shape[1:3] == first
    assert blk["conv2"]["__call__"][0].shape[1:3] == (8, 8)
    assert blk["downsample_conv"]["__call__"][0].shape[1:3] == (8, 8)


def _np_pool(x, pads):
    """Max over 3x3 windows with stride 2 of x (N, H, W, C) padded with -inf by pads."""
    x = np.pad(x, ((0, 0), pads[0], pads[1], (0, 0)), constant_values=-np.inf)
    h = (x.shape[1] - 3) // 2 + 1
    w = (x.shape[2] - 3) // 2 + 1
    out = np.empty((x.shape[0], h, w, x.shape[3]), x.dtype)
    for i in range(h):
        for j in range(w):
            out[:, i, j] = x[:, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3].max(axis=(1, 2))
    return out


@pytest.mark.parametrize("h,w", [(8, 8), (7, 9), (5, 6)])
def test_max_pool_semantics(h, w):
    x = -np.abs(np.random.default_rng(1).standard_normal((2, h, w, 3))).astype(np.float32) - 1
    got = np.asarray(max_pool_3x3_s2(jnp.asarray(x), "pytorch"))
    np.testing.assert_array_equal(got, _np_pool(x, ((1, 1), (1, 1))))  # pad never wins
    # caffe ceil mode: output ceil((n - 3) / 2) + 1, windows start at 0 (one pixel shift).
    got_c = np.asarray(max_pool_3x3_s2(jnp.asarray(x), "caffe"))
    assert got_c.shape[1:3] == (-(-(h - 3) // 2) + 1, -(-(w - 3) // 2) + 1)
    np.testing.assert_array_equal(got_c, _np_pool(x, ((0, (h - 3) % 2), (0, (w - 3) % 2))))
    with pytest.raises(ValueError):
        max_pool_3x3_s2(jnp.asarray(x), "nope")


def test_normalise_image():
    img = np.array([[[[10.0, 20.0, 30.0]]]], np.float32)  # one RGB pixel
    c = np.asarray(normalise_image(img, "caffe"))
    # the authors' caffe means (B, G, R), to their four decimals
    np.testing.assert_allclose(c[0, 0, 0], [30 - 102.9801, 20 - 115.9465, 10 - 122.7717],
                               rtol=1e-6)
    t = normalise_image(img, "torchvision", xp=np)
    assert isinstance(t, np.ndarray) and t.dtype == np.float32
    want = (np.array([10, 20, 30]) / 255 - np.array([0.485, 0.456, 0.406])) / np.array(
        [0.229, 0.224, 0.225]
    )
    np.testing.assert_allclose(t[0, 0, 0], want, rtol=1e-5)
    assert pixel_normalisation("caffe").channel_order == "BGR"
    assert pixel_normalisation("torchvision").channel_order == "RGB"
    with pytest.raises(ValueError):
        pixel_normalisation("bgr")


def test_bfloat16_compute_keeps_float32_params():
    m32 = ResNetC4("tiny")
    m16 = ResNetC4("tiny", dtype=jnp.bfloat16)
    x = jax.random.normal(KEY, (1, 64, 64, 3))
    v = random_variables(m32, x)
    assert {a.dtype for a in jax.tree.leaves(jax.eval_shape(m16.init, KEY, x))} == {
        jnp.dtype(jnp.float32)
    }
    y32 = jax.jit(m32.apply)(v, x)
    y16 = jax.jit(m16.apply)(v, x)
    assert y16.dtype == jnp.bfloat16
    err = float(jnp.max(jnp.abs(y16.astype(jnp.float32) - y32)) / jnp.max(jnp.abs(y32)))
    assert err < 0.05


def test_conv5_head_options_and_errors():
    h = ResNetConv5Head(18, stride=2)
    r = jnp.zeros((1, 7, 7, 256))
    assert jax.eval_shape(h.apply, jax.eval_shape(h.init, KEY, r), r).shape == (1, 4, 4, 512)
    with pytest.raises(ValueError, match="expects 256 input channels"):
        ResNetConv5Head(18).init(KEY, jnp.zeros((1, 7, 7, 1024)))
    h1 = ResNetConv5Head(50, num_blocks=1, base_width=8)
    v = jax.eval_shape(h1.init, KEY, jnp.zeros((1, 7, 7, 128)))
    assert list(v["params"]["layer4"]) == ["block_0"]
    with pytest.raises(ValueError, match="unknown ResNet depth"):
        out_channels(34)


def test_no_loops_in_the_graph():
    """Blocks are unrolled: no scan / while in the differentiated graph (slow on XLA:CPU)."""
    m = ResNetC4(50, stage_sizes=(2, 2, 2), base_width=8)
    x = jnp.zeros((1, 32, 32, 3))
    v = random_variables(m, x)
    jaxpr = jax.make_jaxpr(jax.grad(lambda p: jnp.sum(m.apply({**v, "params": p}, x))))(v["params"])
    text = str(jaxpr)
    assert "scan" not in text and "while" not in text
