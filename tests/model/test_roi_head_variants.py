"""The RoI head variants: "mlp" object / relation heads, box masks and the pixel branch.

* ``geometry.boxes.box_coverage_grid`` against a supersampled rasterisation on random boxes
  (and one hand-worked case);
* the network with every variant on: the parameter tree has the modules the config asks for
  (and no conv5 copy), a train step compiles once and gives finite losses, ``predict`` works;
* the box masks make the union branch ordered: (i, j) and (j, i) get different union features;
* the pixel branch reads only the pixels inside the union box;
* pretrained weights load into a network without conv5 heads (backbone only).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_setup import placed_train_step

from mtgrasp_jax.geometry.boxes import box_coverage_grid, union_box
from mtgrasp_jax.model.heads import region_comparison
from mtgrasp_jax.model.network import MultiTaskNet, roi_head_kind
from mtgrasp_jax.training.step import LOSS_TERMS, build_model, init_state, shard_batch


def _coverage_by_supersampling(box, frame, grid, n=400):
    """Reference: share of an n x n point lattice of each cell that falls inside the box."""
    fx1, fy1, fx2, fy2 = frame
    out = np.zeros((grid, grid))
    for iy in range(grid):
        for ix in range(grid):
            cx1 = fx1 + (fx2 - fx1) * ix / grid
            cx2 = fx1 + (fx2 - fx1) * (ix + 1) / grid
            cy1 = fy1 + (fy2 - fy1) * iy / grid
            cy2 = fy1 + (fy2 - fy1) * (iy + 1) / grid
            xs = cx1 + (np.arange(n) + 0.5) / n * (cx2 - cx1)
            ys = cy1 + (np.arange(n) + 0.5) / n * (cy2 - cy1)
            inx = (xs >= box[0]) & (xs < box[2])
            iny = (ys >= box[1]) & (ys < box[3])
            out[iy, ix] = inx.mean() * iny.mean()
    return out


def test_box_coverage_grid_hand_worked():
    # Frame 0..4 x 0..2 in a 2 x 2 grid: cells are 2 wide, 1 high. The box covers x 1..4,
    # y 0.5..2: left cells half in x, top cells half in y.
    got = box_coverage_grid(np.array([1.0, 0.5, 4.0, 2.0]), np.array([0.0, 0.0, 4.0, 2.0]), 2)
    np.testing.assert_allclose(got, [[0.25, 0.5], [0.5, 1.0]], atol=1e-6)


def test_box_coverage_grid_matches_supersampling_on_random_boxes():
    rng = np.random.default_rng(3)
    for _ in range(25):
        a = np.sort(rng.uniform(0, 100, (2, 2)), axis=0)
        b = np.sort(rng.uniform(0, 100, (2, 2)), axis=0)
        box = np.array([a[0, 0], a[0, 1], a[1, 0], a[1, 1]])
        other = np.array([b[0, 0], b[0, 1], b[1, 0], b[1, 1]])
        frame = union_box(box, other)
        if rng.uniform() < 0.3:  # a frame that does not contain the box
            frame = other
        grid = int(rng.integers(2, 9))
        got = np.asarray(box_coverage_grid(box, frame, grid, xp=jnp))
        want = _coverage_by_supersampling(box, frame, grid)
        np.testing.assert_allclose(got, want, atol=5e-3)
    # Batched shapes, and a degenerate frame gives zeros (no NaN).
    boxes = rng.uniform(0, 50, (3, 5, 4))
    assert box_coverage_grid(boxes, boxes, 4).shape == (3, 5, 4, 4)
    z = box_coverage_grid(np.array([1.0, 1, 5, 5]), np.array([2.0, 2, 2, 6]), 3)
    assert np.all(np.isfinite(z)) and np.all(z[:, :] == 0)


def _predict_on_noise(config, model, state):
    """``predict`` (jitted) on one uniform-noise canvas of the config -> its outputs."""
    h, w = config.data.canvas
    img = np.random.default_rng(0).uniform(0, 255, (1, h, w, 3)).astype(np.float32)
    return jax.jit(lambda v, x, s: model.apply(v, x, s, method=MultiTaskNet.predict))(
        {"params": state.params, "frozen": state.frozen}, img, np.array([[h, w]], np.int32))


@pytest.fixture()
def variant(tiny):
    """The tiny config with every head variant on (whatever the synthetic default is)."""
    m = tiny.model
    m.roi.head = "mlp"
    m.roi.mlp_dims = (24, 16)
    m.roi.context_scale = 2.0
    m.relation.head = "mlp"
    m.relation.mlp_dims = (12,)
    m.relation.box_masks = True
    m.relation.pixel_size = 12
    m.relation.pixel_widths = (4, 8)
    m.relation.pixel_embed = 6
    m.relation.pixel_dims = (10,)
    m.relation.region_stats = True
    m.relation.region_embed = 5
    m.relation.region_dims = (7,)
    return tiny


def test_variant_modules_train_step_and_predict(variant):
    model = build_model(variant)
    state, tx = init_state(variant, model)
    top = set(state.params)
    assert {"obj_mlp", "rel_mlp_o1", "rel_mlp_o2", "rel_mlp_union", "rel_pixels",
            "rel_region"} <= top
    assert not any("conv5" in k for k in top), top
    assert state.params["obj_mlp"]["fc0"]["kernel"].shape[1] == 24
    # The union MLP sees C4 + 2 mask channels per RoIAlign bin.
    g = variant.model.roi.pool_size
    c4 = state.params["backbone"]["layer3"]["block_0"]["conv1"]["kernel"].shape[-1]
    assert state.params["rel_mlp_union"]["fc0"]["kernel"].shape[0] == g * g * (c4 + 2)
    # The object MLP sees the box and its context RoI: 2 C4 channels per bin.
    assert state.params["obj_mlp"]["fc0"]["kernel"].shape[0] == g * g * 2 * c4
    assert state.params["rel_pixels"]["conv0"]["kernel"].shape == (3, 3, 5, 4)
    assert state.params["rel_region"]["embed"]["kernel"].shape == (1, 1, c4, 5)
    # The relation classifier sees o1, o2, union (+ pixel 10 + region 7) features.
    assert state.params["relation_head"]["fc0"]["kernel"].shape[0] == 12 * 3 + 10 + 7

    state, step, mesh, it = placed_train_step(variant, model, state, tx)
    before = jax.device_get(state.params["rel_pixels"])
    before_region = jax.device_get(state.params["rel_region"])
    for _ in range(3):
        state, metrics = step(state, shard_batch(next(it), mesh))
        m = jax.device_get(metrics)
        for k in ("loss", *LOSS_TERMS):
            assert np.isfinite(m[k]), k
    assert step._cache_size() == 1
    after = jax.device_get(state.params["rel_pixels"])
    assert not np.array_equal(before["conv0"]["kernel"], after["conv0"]["kernel"])
    after_region = jax.device_get(state.params["rel_region"])
    assert not np.array_equal(before_region["embed"]["kernel"], after_region["embed"]["kernel"])

    out = _predict_on_noise(variant, model, state)
    d = variant.model.relation.max_objects
    assert out["relations"].shape == (1, d, d, 3)
    assert np.all(np.isfinite(np.asarray(out["relations"])))


def test_box_masks_make_the_union_branch_ordered(variant):
    model = build_model(variant)
    state, _ = init_state(variant, model)
    v = {"params": state.params, "frozen": state.frozen}
    g = variant.model.roi.pool_size
    rng = np.random.default_rng(1)
    c4 = state.params["backbone"]["layer3"]["block_0"]["conv1"]["kernel"].shape[-1]
    pooled = jnp.asarray(rng.normal(size=(1, g, g, c4)), jnp.float32)
    b1 = jnp.array([[[10.0, 10, 40, 30]]])
    b2 = jnp.array([[[30.0, 20, 60, 70]]])
    u = union_box(b1, b2, xp=jnp)

    def union_vec(m, pooled, x, y):
        return m.roi_vectors("rel_union", m.add_box_masks(pooled, x, y, u))

    ij = model.apply(v, pooled, b1, b2, method=union_vec)
    ji = model.apply(v, pooled, b2, b1, method=union_vec)
    assert float(jnp.max(jnp.abs(ij - ji))) > 1e-4


def test_pixel_branch_reads_only_the_union_box(variant):
    model = build_model(variant)
    state, _ = init_state(variant, model)
    v = {"params": state.params, "frozen": state.frozen}
    h, w = variant.data.canvas
    rng = np.random.default_rng(2)
    img = rng.uniform(0, 255, (1, h, w, 3)).astype(np.float32)
    b1 = jnp.array([[[10.0, 12, 40, 30]]])
    b2 = jnp.array([[[30.0, 20, 50, 44]]])
    u = union_box(b1, b2, xp=jnp)   # x 10..50, y 12..44

    def fp(m, images):
        return m.pair_pixel_vectors(images, b1, b2, u)

    f = jax.jit(lambda v, x: model.apply(v, x, method=fp))
    base = np.asarray(f(v, img))
    outside = img.copy()
    outside[0, 50:] = 0.0     # rows below the union (a bilinear sample reaches row y2 + 1)
    outside[0, :, 56:] = 0.0  # columns right of it
    np.testing.assert_array_equal(np.asarray(f(v, outside)), base)
    inside = img.copy()
    inside[0, 20:36, 20:40] = 255.0 - inside[0, 20:36, 20:40]
    assert float(np.max(np.abs(np.asarray(f(v, inside)) - base))) > 1e-4
    # (o1, o2) swapped: the masks swap, so the pair is ordered here too.
    swapped = jax.jit(lambda v, x: model.apply(
        v, x, method=lambda m, x: m.pair_pixel_vectors(x, b2, b1, u)))(v, img)
    assert float(np.max(np.abs(np.asarray(swapped) - base))) > 1e-4


def test_region_comparison_matches_numpy_on_random_inputs():
    rng = np.random.default_rng(3)
    f = rng.normal(size=(6, 5, 5, 4))
    m1 = rng.uniform(size=(6, 5, 5, 1)) * (rng.uniform(size=(6, 5, 5, 1)) > 0.3)
    m2 = rng.uniform(size=(6, 5, 5, 1)) * (rng.uniform(size=(6, 5, 5, 1)) > 0.3)
    m2[0] = 0.0   # an empty o2 (and overlap) region: mean 0, no NaN
    got = np.asarray(region_comparison(jnp.asarray(f), jnp.asarray(m1), jnp.asarray(m2)))
    want = []
    for p in range(6):
        means = []
        for w in (m1[p] * m2[p], m1[p] * (1 - m2[p]), m2[p] * (1 - m1[p])):
            means.append(sum(f[p, y, x] * w[y, x, 0] for y in range(5) for x in range(5))
                         / (w.sum() + 1e-3))
        fi, f1, f2 = means
        want.append(np.concatenate([fi - f1, fi - f2, (fi - f1) ** 2, (fi - f2) ** 2,
                                    fi, f1, f2]))
    np.testing.assert_allclose(got, np.array(want), rtol=1e-5, atol=1e-6)
    assert np.all(got[0, 16:20] == 0.0) and np.all(got[0, 24:28] == 0.0)   # fi, f2 of p 0
    assert np.all(np.isfinite(got))


def test_gated_region_comparison_matches_numpy_on_random_inputs():
    """relation.gated_regions: region weights region * sigmoid(gate) and the four cell-by-cell
    features, against a loop transcription of the formula; zero gates keep the plain means."""
    rng = np.random.default_rng(7)
    p_, s_, e_ = 5, 4, 3
    f = rng.normal(size=(p_, s_, s_, e_))
    m1 = rng.uniform(size=(p_, s_, s_, 1)) * (rng.uniform(size=(p_, s_, s_, 1)) > 0.3)
    m2 = rng.uniform(size=(p_, s_, s_, 1)) * (rng.uniform(size=(p_, s_, s_, 1)) > 0.3)
    gates = rng.normal(size=(p_, s_, s_, 3)) * 2
    got = np.asarray(region_comparison(jnp.asarray(f), jnp.asarray(m1), jnp.asarray(m2),
                                       jnp.asarray(gates)))
    assert got.shape == (p_, 7 * e_ + 4)

    def sig(x):
        return 1.0 / (1.0 + np.exp(-x))

    def mean(v, w):   # v (s, s, k), w (s, s)
        return (sum(v[y, x] * w[y, x] for y in range(s_) for x in range(s_))
                / (sum(w[y, x] for y in range(s_) for x in range(s_)) + 1e-3))

    for p in range(p_):
        a, b = m1[p, ..., 0], m2[p, ..., 0]
        regions = [a * b, a * (1 - b), b * (1 - a)]
        w = [r * sig(gates[p, ..., k]) for k, r in enumerate(regions)]
        fi, f1, f2 = (mean(f[p], wk) for wk in w)
        d1 = np.array([[np.sum((f[p, y, x] - f1) ** 2) for x in range(s_)] for y in range(s_)])
        d2 = np.array([[np.sum((f[p, y, x] - f2) ** 2) for x in range(s_)] for y in range(s_)])
        p1 = sig(d2 - d1)[..., None]
        want = np.concatenate([fi - f1, fi - f2, (fi - f1) ** 2, (fi - f2) ** 2, fi, f1, f2,
                               mean(p1, w[0]), mean(p1, regions[0]),
                               mean(np.stack([d1, d2], -1), w[0])])
        np.testing.assert_allclose(got[p], want, rtol=1e-5, atol=1e-6)
    # zero gates weight every cell by 1/2: the region means (the first 7E) are the plain ones
    # up to the epsilon (sum(w) / 2 + 1e-3 instead of sum(w) + 1e-3)
    zero = np.asarray(region_comparison(jnp.asarray(f), jnp.asarray(m1), jnp.asarray(m2),
                                        jnp.zeros((p_, s_, s_, 3))))
    plain = np.asarray(region_comparison(jnp.asarray(f), jnp.asarray(m1), jnp.asarray(m2)))
    np.testing.assert_allclose(zero[:, 4 * e_:7 * e_], plain[:, 4 * e_:], rtol=2e-2, atol=2e-3)


def test_region_stats_branch_is_ordered(variant):
    model = build_model(variant)
    state, _ = init_state(variant, model)
    v = {"params": state.params, "frozen": state.frozen}
    g = variant.model.roi.pool_size
    c4 = state.params["backbone"]["layer3"]["block_0"]["conv1"]["kernel"].shape[-1]
    pooled = jnp.asarray(np.random.default_rng(4).normal(size=(1, g, g, c4)), jnp.float32)
    b1 = jnp.array([[[10.0, 10, 40, 30]]])
    b2 = jnp.array([[[30.0, 20, 60, 70]]])
    u = union_box(b1, b2, xp=jnp)

    def region_vec(m, x, y):
        return m.rel_region(pooled, m.union_masks(x, y, u, g))

    ij = model.apply(v, b1, b2, method=region_vec)
    ji = model.apply(v, b2, b1, method=region_vec)
    assert ij.shape == (1, 7)
    assert float(jnp.max(jnp.abs(ij - ji))) > 1e-4


def test_object_head_reads_the_context_but_grasps_do_not(variant):
    """roi.context_scale = 2: features outside a RoI but inside its doubled box change the
    class logits; the pooled RoI (the grasp head's input) does not change."""
    model = build_model(variant)
    state, _ = init_state(variant, model)
    v = {"params": state.params, "frozen": state.frozen}
    c4 = state.params["backbone"]["layer3"]["block_0"]["conv1"]["kernel"].shape[-1]
    rng = np.random.default_rng(6)
    feats = rng.normal(size=(1, 12, 12, c4)).astype(np.float32)
    roi = jnp.array([[[64.0, 64.0, 128.0, 128.0]]])   # feature cells 4-8; doubled: 2-10

    def outputs(m, f):
        return m.object_outputs(f, roi)

    pooled, logits, _ = model.apply(v, feats, method=outputs)
    ring = feats.copy()
    ring[0, 2:3, 2:10] += 5.0   # inside the context box, outside the RoI (and its samples)
    pooled2, logits2, _ = model.apply(v, ring, method=outputs)
    np.testing.assert_array_equal(np.asarray(pooled2), np.asarray(pooled))
    assert float(jnp.max(jnp.abs(logits2 - logits))) > 1e-4
    far = feats.copy()
    far[0, 11, :] += 5.0        # outside the context box
    _, logits3, _ = model.apply(v, far, method=outputs)
    np.testing.assert_allclose(np.asarray(logits3), np.asarray(logits), rtol=1e-6, atol=1e-6)


def test_context_needs_the_mlp_object_head(tiny):
    tiny.model.roi.head = "conv5"
    tiny.model.roi.context_scale = 1.5
    with pytest.raises(ValueError, match="context_scale > 0 needs roi.head = 'mlp'"):
        init_state(tiny, build_model(tiny))


def test_head_kind_is_checked(tiny):
    tiny.model.roi.head = "fpn"
    with pytest.raises(ValueError, match="one of"):
        roi_head_kind(tiny.model.roi)


@pytest.fixture()
def stem_variant(variant):
    """The variant with the pixel branch on the backbone stem's features (no 3x3 convs)."""
    variant.model.relation.pixel_source = "stem"
    variant.model.relation.pixel_widths = ()
    return variant


def test_stem_pixel_source_modules_train_step_and_predict(stem_variant):
    model = build_model(stem_variant)
    state, tx = init_state(stem_variant, model)
    stem_width = state.params["backbone"]["stem"]["conv1"]["kernel"].shape[-1]
    # A 1x1 embedding of the stem's channels and the two masks; no conv layers.
    assert set(state.params["rel_pixels"]) == {"embed", "fc0"}
    assert state.params["rel_pixels"]["embed"]["kernel"].shape == (1, 1, stem_width + 2, 6)

    state, step, mesh, it = placed_train_step(stem_variant, model, state, tx)
    before = jax.device_get(state.params)
    state, metrics = step(state, shard_batch(next(it), mesh))
    m = jax.device_get(metrics)
    for k in ("loss", *LOSS_TERMS):
        assert np.isfinite(m[k]), k
    after = jax.device_get(state.params)
    assert not np.array_equal(before["rel_pixels"]["embed"]["kernel"],
                              after["rel_pixels"]["embed"]["kernel"])
    out = _predict_on_noise(stem_variant, model, state)
    assert np.all(np.isfinite(np.asarray(out["relations"])))


def test_stem_pixels_are_the_stem_output_and_only_the_union_is_read(stem_variant):
    """extract_with_pixels gives extract()'s C4 and the stem's (B, H/4, W/4, Cs) output; the
    branch reads the stem features only inside the union box (at scale 1/4), and the relation
    gradient reaches the stem through them."""
    model = build_model(stem_variant)
    state, _ = init_state(stem_variant, model)
    v = {"params": state.params, "frozen": state.frozen}
    h, w = stem_variant.data.canvas
    img = np.random.default_rng(5).uniform(0, 255, (1, h, w, 3)).astype(np.float32)
    feats, pixels = model.apply(v, img, method=MultiTaskNet.extract_with_pixels)
    np.testing.assert_allclose(np.asarray(feats),
                               np.asarray(model.apply(v, img, method=MultiTaskNet.extract)),
                               rtol=1e-6, atol=1e-6)
    stem_width = state.params["backbone"]["stem"]["conv1"]["kernel"].shape[-1]
    assert pixels.shape == (1, h // 4, w // 4, stem_width)

    b1 = jnp.array([[[16.0, 12, 40, 32]]])
    b2 = jnp.array([[[28.0, 20, 52, 44]]])
    u = union_box(b1, b2, xp=jnp)   # x 16..52, y 12..44: stem cells x 4..13, y 3..11
    f = jax.jit(lambda v, p: model.apply(
        v, p, method=lambda m, p: m.pair_pixel_vectors(p, b1, b2, u)))
    stem = np.asarray(pixels)
    base = np.asarray(f(v, stem))
    outside = stem.copy()
    outside[0, 13:] = 7.0      # rows past the union's last bilinear sample (cell 11 + 1)
    outside[0, :, 15:] = 7.0   # columns past it
    outside[0, :2] = 7.0       # rows before it
    np.testing.assert_array_equal(np.asarray(f(v, outside)), base)
    inside = stem.copy()
    inside[0, 5:9, 6:11] += 3.0
    assert float(np.max(np.abs(np.asarray(f(v, inside)) - base))) > 1e-4

    def rel_sum(params):
        def fn(m, x):
            fts, px = m.extract_with_pixels(x)
            return m.pair_pixel_vectors(px, b1, b2, u).sum()
        return model.apply({"params": params, "frozen": state.frozen}, img, method=fn)

    g = jax.grad(rel_sum)(state.params)
    assert float(jnp.max(jnp.abs(g["backbone"]["stem"]["conv1"]["kernel"]))) > 0


def test_pixel_source_is_checked(variant):
    variant.model.relation.pixel_source = "layer1"
    with pytest.raises(ValueError, match="relation.pixel_source must be one of"):
        init_state(variant, build_model(variant))


@pytest.fixture()
def roi_pixel_variant(variant):
    """The variant with the object head's pixel branch (roi.pixel_size) on."""
    variant.model.roi.pixel_size = 2 * variant.model.roi.pool_size
    variant.model.roi.pixel_widths = (4, 8)
    return variant


def test_roi_pixel_branch_modules_train_step_and_predict(roi_pixel_variant):
    c = roi_pixel_variant
    model = build_model(c)
    state, tx = init_state(c, model)
    g = c.model.roi.pool_size
    c4 = state.params["backbone"]["layer3"]["block_0"]["conv1"]["kernel"].shape[-1]
    # The object MLP sees box + context (2 C4) + the pixel branch's 8 channels per bin.
    assert state.params["obj_mlp"]["fc0"]["kernel"].shape[0] == g * g * (2 * c4 + 8)
    assert state.params["obj_pixels"]["conv0"]["kernel"].shape == (3, 3, 3, 4)
    assert state.params["obj_pixels"]["conv1"]["kernel"].shape == (3, 3, 4, 8)
    state, step, mesh, it = placed_train_step(c, model, state, tx)
    before = jax.device_get(state.params["obj_pixels"]["conv0"]["kernel"])
    for _ in range(2):
        state, metrics = step(state, shard_batch(next(it), mesh))
        assert np.isfinite(float(jax.device_get(metrics)["loss"]))
    after = jax.device_get(state.params["obj_pixels"]["conv0"]["kernel"])
    assert not np.array_equal(before, after)
    out = _predict_on_noise(c, model, state)
    assert np.all(np.isfinite(np.asarray(out["scores"])))


def test_roi_pixel_branch_reads_only_the_rois_pixels(roi_pixel_variant):
    """Pixels inside the RoI change the class logits (not the pooled C4 features the grasp
    head gets); pixels 2 or more px outside it (beyond the bilinear taps) change nothing."""
    c = roi_pixel_variant
    c.model.roi.context_scale = 0.0
    model = build_model(c)
    state, _ = init_state(c, model)
    v = {"params": state.params, "frozen": state.frozen}
    c4 = state.params["backbone"]["layer3"]["block_0"]["conv1"]["kernel"].shape[-1]
    rng = np.random.default_rng(7)
    h, w = c.data.canvas
    feats = rng.normal(size=(1, h // 16, w // 16, c4)).astype(np.float32)
    images = rng.uniform(0, 255, (1, h, w, 3)).astype(np.float32)
    roi = jnp.array([[[20.0, 24.0, 60.0, 64.0]]])

    def outputs(m, f, im):
        return m.object_outputs(f, roi, im)

    pooled, logits, _ = model.apply(v, feats, images, method=outputs)
    inside = images.copy()
    inside[0, 40:44, 30:50] = 255.0 - inside[0, 40:44, 30:50]
    pooled2, logits2, _ = model.apply(v, feats, inside, method=outputs)
    np.testing.assert_array_equal(np.asarray(pooled2), np.asarray(pooled))
    assert float(jnp.max(jnp.abs(logits2 - logits))) > 1e-4
    outside = images.copy()
    outside[0, :22] = 0.0
    outside[0, 66:] = 0.0
    outside[0, :, :18] = 0.0
    outside[0, :, 62:] = 0.0
    _, logits3, _ = model.apply(v, feats, outside, method=outputs)
    np.testing.assert_allclose(np.asarray(logits3), np.asarray(logits), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="needs the images"):
        model.apply(v, feats, None, method=outputs)


def test_roi_pixel_size_is_checked(tiny):
    tiny.model.roi.head = "mlp"
    tiny.model.roi.pixel_size = 15
    tiny.model.roi.pixel_widths = (4, 8)
    with pytest.raises(ValueError, match=r"roi.pixel_size must be roi.pool_size \* 2"):
        init_state(tiny, build_model(tiny))
    tiny.model.roi.head = "conv5"
    tiny.model.roi.pixel_size = 14
    with pytest.raises(ValueError, match="pixel_size > 0 needs roi.head = 'mlp'"):
        init_state(tiny, build_model(tiny))
