"""``configs/vmrd.py``'s network layout, shrunk (``tiny_setup.tiny_paper_config``): conv5
object head and three conv5 relation copies, frozen BatchNorm (and the heads' BatchNorms),
caffe style, backbone and conv5 weights loaded from a file through ``mtgrasp_jax.weights``;
two train steps and ``predict``."""

import jax
import numpy as np
from tiny_setup import placed_train_step, tiny_paper_config

from mtgrasp_jax.model.network import MultiTaskNet, build_model
from mtgrasp_jax.training.step import LOSS_TERMS, init_state, shard_batch
from mtgrasp_jax.weights import expected_torch_keys
from mtgrasp_jax.weights import main as weights_cli
from mtgrasp_jax.weights.layout import flatten_tree


def _random_torch_weights(path):
    """A random ResNet-18 state dict with torchvision's key names and shapes, as ``.npz``
    (``weights.expected_torch_keys``): BN running variances in [0.5, 2], He-scaled kernels."""
    rng = np.random.default_rng(5)
    arrays = {}
    for key, (_, _, _, shape) in expected_torch_keys("resnet18").items():
        if key.endswith("running_var"):
            arrays[key] = rng.uniform(0.5, 2.0, shape)
        elif len(shape) == 4:
            arrays[key] = rng.normal(0, np.sqrt(2.0 / np.prod(shape[1:])), shape)
        else:
            arrays[key] = rng.normal(0, 0.2, shape)
    np.savez(path, **{k: v.astype(np.float32) for k, v in arrays.items()})
    return arrays


def test_paper_layout_loads_weights_trains_and_predicts(tiny_root, tmp_path):
    cfg = tiny_paper_config(tiny_root)
    # ResNet-18 stages (the weights file's), few RoIs and pairs: a few seconds per step.
    b = cfg.model.backbone
    b.depth, b.stage_sizes, b.base_width, b.conv5_blocks = "18", (), 64, 3
    cfg.model.roi.batch_per_image = 4
    cfg.model.relation.max_objects = 2
    torch = _random_torch_weights(tmp_path / "resnet18.npz")
    out = tmp_path / "backbone.npz"
    assert weights_cli(["convert", str(tmp_path / "resnet18.npz"), "--arch", "resnet18",
                        "--style", "caffe", "--out", str(out)]) == 0
    cfg.model.backbone_weights = str(out)
    model = build_model(cfg)
    state, tx = init_state(cfg, model)

    heads = {"obj_conv5", "rel_conv5_o1", "rel_conv5_o2", "rel_conv5_union"}
    assert heads <= set(state.params) and not any("mlp" in k for k in state.params)
    # every conv5 copy starts from the file's layer4, FrozenBN statistics included
    for name in heads:
        np.testing.assert_array_equal(
            np.asarray(state.frozen[name]["layer4"]["block_0"]["bn1"]["var"]),
            torch["layer4.0.bn1.running_var"].astype(np.float32))
        np.testing.assert_array_equal(   # OIHW -> HWIO
            np.asarray(state.params[name]["layer4"]["block_1"]["conv2"]["kernel"]),
            torch["layer4.1.conv2.weight"].astype(np.float32).transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(np.asarray(state.frozen["backbone"]["stem"]["bn1"]["var"]),
                                  torch["bn1.running_var"].astype(np.float32))

    frozen_before = jax.device_get(state.frozen)
    stem_before = jax.device_get(state.params["backbone"]["stem"])
    state, step, mesh, it = placed_train_step(cfg, model, state, tx)
    for _ in range(2):
        state, metrics = step(state, shard_batch(next(it), mesh))
        m = jax.device_get(metrics)
        for k in ("loss", *LOSS_TERMS):
            assert np.isfinite(m[k]), k
    # frozen BN statistics (the grasp trunk's eval-mode ones too) and the frozen stem never
    # change, the relation MLP's BatchNorm1d running statistics move; the conv5 copies train
    # apart
    after = flatten_tree(jax.device_get(state.frozen))
    moved = []
    for path, v in flatten_tree(frozen_before).items():
        if path[0] == "relation_head":
            moved.append(not np.array_equal(v, after[path]))
        else:
            np.testing.assert_array_equal(v, after[path])
    assert len(moved) == 2 * len(cfg.model.relation.hidden) and all(moved)  # mean, var
    assert {"bn1", "bn2", "bn3"} <= set(state.params["grasp_head"]["block0"])
    for a, b in zip(jax.tree.leaves(stem_before),
                    jax.tree.leaves(jax.device_get(state.params["backbone"]["stem"])),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    k = {n: np.asarray(state.params[n]["layer4"]["block_0"]["conv1"]["kernel"]) for n in heads}
    assert not np.array_equal(k["obj_conv5"], k["rel_conv5_o1"])
    assert not np.array_equal(k["rel_conv5_o1"], k["rel_conv5_union"])

    h, w = cfg.data.canvas
    img = np.random.default_rng(0).uniform(0, 255, (1, h, w, 3)).astype(np.float32)
    out = jax.jit(lambda v, x: model.apply(v, x, np.array([[h, w]], np.int32),
                                           method=MultiTaskNet.predict))(
        {"params": state.params, "frozen": state.frozen}, img)
    d = cfg.model.relation.max_objects
    n = cfg.model.test.max_detections
    assert out["boxes"].shape == (1, n, 4)
    assert out["grasps"].shape == (1, n, cfg.model.grasp.top_n, 5)
    assert out["relations"].shape == (1, d, d, 3)
    for v in jax.tree.leaves(out):
        assert np.all(np.isfinite(np.asarray(v, np.float64)))
