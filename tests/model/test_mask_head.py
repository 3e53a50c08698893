"""``model.mask``: the object mask head, its targets and the mask pair features.

* ``heads.mask_pair_features`` against a NumPy transcription of its formula on random masks,
  and one hand-worked pair;
* ``targets.object_mask_targets`` against block means of the pixel masks (random block masks
  on boxes whose cells are 2 x 2 pixels, where RoIAlign's samples hit the pixel centres);
* the network: the parameters exist, a train step trains the mask head with a finite "mask"
  term, the relation logits depend on the mask features, ``predict`` works; the errors for a
  batch without masks and for the ONNX export.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_setup import assert_steps_train_head, placed_train_step

from mtgrasp_jax.labels import NONE, PARENT
from mtgrasp_jax.model.heads import mask_pair_features
from mtgrasp_jax.model.network import MultiTaskNet
from mtgrasp_jax.targets import object_mask_targets
from mtgrasp_jax.training.step import build_model, init_state


def _features_reference(m1, m2, eps=1.0):
    a1, v1, a2, v2 = m1[..., 0], m1[..., 1], m2[..., 0], m2[..., 1]
    out = []
    for k in range(a1.shape[0]):
        o = float(np.sum(a1[k] * a2[k]))
        seen1 = float(np.sum(a1[k] * a2[k] * v1[k])) / (o + eps)
        seen2 = float(np.sum(a1[k] * a2[k] * v2[k])) / (o + eps)
        hid1 = float(np.sum(a1[k] * a2[k] * (a1[k] - v1[k]))) / (o + eps)
        hid2 = float(np.sum(a1[k] * a2[k] * (a2[k] - v2[k]))) / (o + eps)
        out.append([o / (a1[k].sum() + eps), o / (a2[k].sum() + eps), seen1, seen2,
                    seen1 - seen2, hid1 - hid2, o / a1[k].size])
    return np.asarray(out)


def test_mask_pair_features_match_numpy_on_random_masks():
    rng = np.random.default_rng(0)
    m1, m2 = rng.uniform(size=(2, 7, 6, 6, 2))
    got = np.asarray(mask_pair_features(jnp.asarray(m1), jnp.asarray(m2)))
    np.testing.assert_allclose(got, _features_reference(m1, m2), rtol=1e-5, atol=1e-6)


def test_mask_pair_features_hand_worked():
    # 4 x 4 grid; o1 fills the left 3 columns, o2 the right 2: they overlap in column 2
    # (4 cells), where o1 is seen (o1 lies on o2).
    a1 = np.zeros((4, 4))
    a1[:, :3] = 1
    a2 = np.zeros((4, 4))
    a2[:, 2:] = 1
    v1 = a1.copy()
    v2 = a2.copy()
    v2[:, 2] = 0
    f = np.asarray(mask_pair_features(jnp.asarray(np.stack([a1, v1], -1)),
                                      jnp.asarray(np.stack([a2, v2], -1)), eps=0.0))
    np.testing.assert_allclose(f, [4 / 12, 4 / 8, 1.0, 0.0, 1.0, -1.0, 4 / 16], atol=1e-6)


def test_object_mask_targets_are_block_means_of_the_pixel_masks():
    rng = np.random.default_rng(1)
    b, m, s, hw = 2, 4, 6, 48
    # Masks constant on 2 x 2 pixel blocks, boxes on even pixels, 2 S pixels a side: each of
    # the S x S cells of a box is one block.
    blocks = rng.uniform(size=(b, m, hw // 2, hw // 2)) < 0.5
    full = np.repeat(np.repeat(blocks, 2, axis=2), 2, axis=3)              # (B, M, H, W)
    packed = np.zeros((b, hw, hw), np.uint16)
    for k in range(m):
        packed |= full[:, k].astype(np.uint16) << k
    corners = rng.integers(0, (hw - 2 * s) // 2 + 1, (b, m, 2)) * 2
    boxes = np.concatenate([corners, corners + 2 * s], -1).astype(np.float32)
    valid = np.array([[True, True, True, False], [True, True, False, False]])
    rel = np.full((b, m, m), NONE, np.int32)
    rel[0, 0, 1], rel[0, 0, 2], rel[0, 1, 2] = PARENT, PARENT, PARENT   # 0 < 1 < 2 (on top)
    rel[0, 1, 0] = rel[0, 2, 0] = rel[0, 2, 1] = 1 - PARENT
    rel[1, 1, 0], rel[1, 0, 1] = PARENT, 1 - PARENT                     # 1 under 0
    rel[0, 2, 3] = PARENT   # the invalid slot 3 must not hide anything
    d = 3
    # The first d GT boxes themselves, then random boxes standing for random owners (RoIs).
    r = 5
    owner = np.concatenate([np.tile(np.arange(d), (b, 1)), rng.integers(0, m, (b, r))], 1)
    more = rng.integers(0, (hw - 2 * s) // 2 + 1, (b, r, 2)) * 2
    cut = np.concatenate([boxes[:, :d], np.concatenate([more, more + 2 * s], -1)], 1)
    got = np.asarray(object_mask_targets(jnp.asarray(packed), jnp.asarray(cut, jnp.float32),
                                         jnp.asarray(owner, jnp.int32), jnp.asarray(valid),
                                         jnp.asarray(rel), s))
    assert got.shape == (b, d + r, s, s, 2)
    for i in range(b):
        for n in range(d + r):
            k = owner[i, n]
            if not valid[i, k]:
                assert not np.any(got[i, n])
                continue
            above = [j for j in range(m) if valid[i, j] and rel[i, k, j] == PARENT]
            vis = full[i, k] & ~np.any(full[i, above], axis=0) if above else full[i, k]
            x1, y1 = (int(v) for v in cut[i, n, :2])
            for c, pix in enumerate((full[i, k], vis)):
                crop = pix[y1:y1 + 2 * s, x1:x1 + 2 * s].astype(float)
                want = crop.reshape(s, 2, s, 2).mean(axis=(1, 3))
                np.testing.assert_allclose(got[i, n, :, :, c], want, atol=1e-6)


@pytest.fixture()
def masked(tiny):
    tiny.data.object_masks = True
    mk = tiny.model.mask
    mk.enabled = True
    mk.widths = (8, 8)
    mk.pair_grid = 8
    mk.train_rois = 4
    return tiny


def test_mask_head_trains_and_feeds_the_relation_head(masked):
    model = build_model(masked)
    state, tx = init_state(masked, model)
    g = masked.model.roi.pool_size
    assert state.params["rel_masks"]["logits"]["kernel"].shape == (1, 1, 8, 2)
    assert state.params["rel_mask_fc"]["kernel"].shape == (7, 32)
    state, step, mesh, it = placed_train_step(masked, model, state, tx)
    batch = next(it)
    assert batch["masks"].shape == (2, 96, 96) and batch["masks"].any()
    out = jax.jit(lambda v, bt: model.apply(v, bt, jax.random.PRNGKey(0), False,
                                            method=MultiTaskNet.train_outputs))(
        {"params": state.params, "frozen": state.frozen}, batch)
    d = masked.model.relation.max_objects
    # The D GT slots, then the first 4 foreground RoI slots.
    assert out["mask_logits"].shape == (2, d + 4, 2 * g, 2 * g, 2)
    assert out["mask_targets"].shape == out["mask_logits"].shape
    np.testing.assert_array_equal(np.asarray(out["mask_valid"])[:, :d],
                                  np.asarray(batch["object_valid"])[:, :d])
    t = np.asarray(out["mask_targets"])
    assert t.min() >= 0 and t.max() <= 1 and t[..., 0].max() > 0.9
    assert np.all(t[..., 1] <= t[..., 0] + 1e-6)      # visible is part of the full mask
    state = assert_steps_train_head(step, state, it, mesh, "mask", "rel_masks")

    # The relation logits read the mask features: zeroing their Dense changes them.
    v = {"params": jax.device_get(state.params), "frozen": jax.device_get(state.frozen)}
    h, w = masked.data.canvas
    img = np.random.default_rng(0).uniform(0, 255, (1, h, w, 3)).astype(np.float32)
    boxes = jnp.array([[[10.0, 10, 50, 50], [30.0, 30, 80, 70], [5.0, 40, 40, 90]]])
    valid = jnp.ones((1, 3), bool)

    def rel(m, x):
        feats, pixels = m.extract_with_pixels(x)
        return m.relation_outputs(feats, boxes, valid, pixels)[0]

    f = jax.jit(lambda v, x: model.apply(v, x, method=rel))
    base = np.asarray(f(v, img))
    p2 = dict(v["params"])
    p2["rel_mask_fc"] = jax.tree_util.tree_map(jnp.zeros_like, p2["rel_mask_fc"])
    p2["rel_mask_fc"]["bias"] = p2["rel_mask_fc"]["bias"] + 1.0
    assert float(np.max(np.abs(np.asarray(f({**v, "params": p2}, img)) - base))) > 1e-5

    pred = jax.jit(lambda v, x, s: model.apply(v, x, s, method=MultiTaskNet.predict))(
        v, img, np.array([[h, w]], np.int32))
    assert np.all(np.isfinite(np.asarray(pred["relations"])))


def test_mask_pixels_reach_the_head_only_from_inside_the_box(masked):
    masked.model.mask.pixels = True
    model = build_model(masked)
    state, _ = init_state(masked, model)
    # After the upsampling the head sees widths[-1] channels + the RGB crop.
    assert state.params["rel_masks"]["conv_up"]["kernel"].shape == (3, 3, 8 + 3, 8)
    v = {"params": state.params, "frozen": state.frozen}
    h, w = masked.data.canvas
    img = np.random.default_rng(3).uniform(0, 255, (1, h, w, 3)).astype(np.float32)
    boxes = jnp.array([[[20.0, 16, 52, 48]]])

    def masks(m, x):
        feats = m.extract(jnp.zeros_like(x))   # the same C4 features for every image
        return m.object_masks(m.pool(feats, boxes).reshape((1, 1) + (7, 7, -1)), boxes, x)

    f = jax.jit(lambda v, x: model.apply(v, x, method=masks))
    base = np.asarray(f(v, img))
    outside = img.copy()
    outside[0, 50:] = 0.0
    outside[0, :, 55:] = 0.0
    outside[0, :14] = 0.0
    np.testing.assert_array_equal(np.asarray(f(v, outside)), base)
    inside = img.copy()
    inside[0, 24:44, 24:44] = 255.0 - inside[0, 24:44, 24:44]
    assert float(np.max(np.abs(np.asarray(f(v, inside)) - base))) > 1e-5


def test_mask_head_without_masks_in_the_batch_is_a_clear_error(masked):
    masked.data.object_masks = False
    with pytest.raises(ValueError, match="data.object_masks = True"):
        init_state(masked)


def test_onnx_export_refuses_the_mask_head(masked, tmp_path):
    from mtgrasp_jax.onnx_export import export_onnx

    # The option is checked before any graph is built: no weights needed.
    with pytest.raises(ValueError, match="model.mask .the object mask head. is not in the ONNX"):
        export_onnx(masked, build_model(masked), None, tmp_path / "onnx")
    assert not (tmp_path / "onnx").exists()
