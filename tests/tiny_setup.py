"""The tiny config the tests train, its train step placed on a device mesh, a check of an
option's head in its train steps, and the losses of two train steps on a device mesh
(importable from tests and their subprocesses)."""


def tiny_config(root):
    """The synthetic config shrunk to seconds per step on a CPU (96x96 canvas)."""
    from configs import get_config

    c = get_config("synthetic")
    d = c.data
    d.root = str(root)
    d.short_side = d.max_size = 96
    d.canvas = (96, 96)
    d.max_objects = 4
    d.max_grasps = 16
    d.synthetic.num_train = 8
    d.synthetic.num_test = 4
    d.synthetic.image_size = (96, 96)
    d.synthetic.max_objects = 3
    m = c.model
    m.backbone.base_width = 8
    m.rpn.hidden = 16
    m.rpn.scales = (2, 4)
    m.rpn.ratios = (0.5, 1.0, 2.0)
    m.rpn.pre_nms_train = 64
    m.rpn.post_nms_train = 32
    m.rpn.pre_nms_test = 64
    m.rpn.post_nms_test = 16
    m.rpn.batch_per_image = 32
    m.roi.batch_per_image = 16
    m.grasp.head_width = 8
    m.relation.max_objects = 3
    m.relation.hidden = (16,)
    m.relation.online_after_steps = 10**9
    m.dedup.enabled = False   # its own tests (tests/perception/test_dedup.py) turn it on
    m.test.max_detections = 5
    t = c.train
    t.batch_size = 2
    t.num_steps = 4
    t.lr_schedule = "step"   # a cosine over 4 steps would stop tests that run more steps
    t.warmup_steps = 0
    t.checkpoint_every = 2
    t.log_every = 1
    return c


def tiny_paper_config(root):
    """``configs/vmrd.py``'s network layout (caffe-style bottleneck ResNet, frozen BatchNorm,
    frozen stem and layer1, conv5 object head and three conv5 relation copies) shrunk to a
    tiny backbone on the tiny synthetic scenes (the tiny config's data and sampling sizes)."""
    from configs import get_config

    c = get_config("vmrd")
    small = tiny_config(root)
    c.data = small.data
    groups = {k: c.train[k] for k in ("bias_lr_factor", "decay_norm_scales")}
    c.train = small.train
    c.train.update(groups)      # configs/vmrd.py's optimizer groups (the authors')
    m = c.model
    b = m.backbone
    b.depth = "50"
    b.stage_sizes = (1, 1, 1)
    b.base_width = 4
    b.conv5_blocks = 1
    for section in ("rpn", "roi", "test"):
        for key in ("hidden", "scales", "ratios", "pre_nms_train", "post_nms_train",
                    "pre_nms_test", "post_nms_test", "batch_per_image", "max_detections"):
            if key in small.model[section]:
                m[section][key] = small.model[section][key]
    m.grasp.head_width = 8
    m.relation.max_objects = 3
    m.relation.hidden = (16,)
    m.relation.online_after_steps = 10**9
    c.train.lr = 1e-3
    return c


def assert_steps_train_head(step, state, it, mesh, term: str, head: str, steps: int = 2):
    """Run ``steps`` train steps on batches of ``it``: each logs a finite, positive ``term``,
    and the kernel of ``params[head]["conv0"]`` changes. Returns the trained state."""
    import jax
    import numpy as np

    from mtgrasp_jax.training.step import shard_batch

    before = jax.device_get(state.params[head])
    for _ in range(steps):
        state, metrics = step(state, shard_batch(next(it), mesh))
        assert np.isfinite(float(metrics[term])) and float(metrics[term]) > 0
    after = jax.device_get(state.params[head])
    assert not np.array_equal(before["conv0"]["kernel"], after["conv0"]["kernel"])
    return state


def placed_train_step(cfg, model, state, tx, devices=None, online_relations: bool = False):
    """``cfg``'s train step on a mesh of ``devices`` (default: the first device), with ``state``
    (``init_state``) placed on it and an iterator over the trainval batches
    -> (state, step, mesh, iterator). ``online_relations``: the online phase's step."""
    import jax

    from mtgrasp_jax.data.sources import load_records
    from mtgrasp_jax.training.loop import make_train_iterator
    from mtgrasp_jax.training.step import make_mesh, make_train_step, place_state

    mesh = make_mesh(jax.devices()[:1] if devices is None else devices)
    state = place_state(state, mesh)
    step = make_train_step(cfg, model, tx, mesh, online_relations=online_relations)
    return state, step, mesh, make_train_iterator(cfg, load_records(cfg, "trainval"))
