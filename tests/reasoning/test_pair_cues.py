"""The synthetic default's RoI heads and pair cues: "mlp" object / relation heads, box masks,
the pixel branch and the region statistics (``layers/roi_mlp.py``, ``reasoning/pair_cues.py``).

* ``geometry.boxes.box_coverage_grid`` against a supersampled rasterisation on random boxes
  (and one hand-worked case);
* the network with every cue on: the parameter tree has the modules the config asks for
  (and no conv5 copy), a train step compiles once and gives finite losses, ``predict`` works;
* the box masks make the union branch ordered: (i, j) and (j, i) get different union features;
* the pixel branch reads only the pixels inside the union box;
* ``region_comparison`` against a loop transcription; the region statistics are ordered;
* the head kinds and the box masks' need of the "mlp" union branch are checked.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_setup import placed_train_step

from mtgrasp_jax.geometry.boxes import box_coverage_grid, union_box
from mtgrasp_jax.model.network import MultiTaskNet, build_model
from mtgrasp_jax.reasoning.pair_cues import region_comparison, union_masks, union_pixels
from mtgrasp_jax.training.step import LOSS_TERMS, init_state, shard_batch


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
    # The object MLP sees the flattened pooled RoI.
    assert state.params["obj_mlp"]["fc0"]["kernel"].shape[0] == g * g * c4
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
        masks = union_masks(x, y, u, g).astype(pooled.dtype)
        return m.relation.union(jnp.concatenate([pooled, masks], axis=-1))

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

    s = variant.model.relation.pixel_size
    style = variant.model.backbone.style

    def fp(m, images):
        return m.relation.pixels(union_pixels(images, b1, b2, u, s, style))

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
        v, x, method=lambda m, x: m.relation.pixels(union_pixels(x, b2, b1, u, s, style))))(v, img)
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
        return m.relation.region(pooled, union_masks(x, y, u, g))

    ij = model.apply(v, b1, b2, method=region_vec)
    ji = model.apply(v, b2, b1, method=region_vec)
    assert ij.shape == (1, 7)
    assert float(jnp.max(jnp.abs(ij - ji))) > 1e-4


def test_head_kind_is_checked(tiny):
    tiny.model.roi.head = "fpn"
    with pytest.raises(ValueError, match=r"model.roi.head must be one of \('conv5', 'mlp'\)"):
        init_state(tiny, build_model(tiny))


def test_box_masks_need_the_mlp_relation_head(tiny):
    tiny.model.relation.head = "conv5"
    tiny.model.relation.box_masks = True
    with pytest.raises(ValueError, match="box_masks needs model.relation.head = 'mlp'"):
        init_state(tiny, build_model(tiny))
