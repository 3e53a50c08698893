"""The jitted train step: one compilation per epoch, frozen parameters, losses falling."""

import functools

import jax
import numpy as np

from mtgrasp_jax.data.sources import load_records
from mtgrasp_jax.model.network import MultiTaskNet, build_model
from mtgrasp_jax.ops.anchors import rpn_anchors
from mtgrasp_jax.train_state.state import dummy_batch
from mtgrasp_jax.training.loop import make_train_iterator
from mtgrasp_jax.training.step import (
    LOSS_TERMS,
    compute_losses,
    init_state,
    make_mesh,
    make_train_step,
    place_state,
    shard_batch,
)


def _setup(cfg):
    model = build_model(cfg)
    state, tx = init_state(cfg, model)
    mesh = make_mesh(jax.devices()[:1])
    return model, place_state(state, mesh), tx, mesh


def test_one_compilation_for_a_whole_epoch_and_finite_losses(tiny):
    model, state, tx, mesh = _setup(tiny)
    step = make_train_step(tiny, model, tx, mesh)
    records = load_records(tiny, "trainval")
    it = make_train_iterator(tiny, records)
    n_batches = len(records) // tiny.train.batch_size
    for _ in range(n_batches + 1):  # a whole epoch and one batch of the next
        state, metrics = step(state, shard_batch(next(it), mesh))
        m = jax.device_get(metrics)
        for k in ("loss", *LOSS_TERMS):
            assert np.isfinite(m[k]), k
    assert step._cache_size() == 1
    assert int(state.step) == n_batches + 1


def test_frozen_stages_do_not_change_and_others_do(tiny):
    tiny.model.backbone.frozen_stages = ("stem", "layer1")
    model, state, tx, mesh = _setup(tiny)
    before = jax.device_get(state.params)
    frozen_before = jax.device_get(state.frozen)
    step = make_train_step(tiny, model, tx, mesh)
    records = load_records(tiny, "trainval")
    state, _ = step(state, shard_batch(next(make_train_iterator(tiny, records)), mesh))
    after = jax.device_get(state.params)
    for stage in ("stem", "layer1"):
        for a, b in zip(jax.tree_util.tree_leaves(before["backbone"][stage]),
                        jax.tree_util.tree_leaves(after["backbone"][stage]), strict=True):
            np.testing.assert_array_equal(a, b)
    changed = [not np.array_equal(a, b) for a, b in zip(
        jax.tree_util.tree_leaves(before["backbone"]["layer3"]),
        jax.tree_util.tree_leaves(after["backbone"]["layer3"]), strict=True)]
    assert any(changed)
    for a, b in zip(jax.tree_util.tree_leaves(frozen_before),
                    jax.tree_util.tree_leaves(jax.device_get(state.frozen)), strict=True):
        np.testing.assert_array_equal(a, b)


def test_overfitting_one_batch_lowers_every_loss_term(tiny):
    tiny.train.lr = 0.01
    tiny.train.grad_clip = 10.0
    model, state, tx, mesh = _setup(tiny)
    step = make_train_step(tiny, model, tx, mesh)
    records = load_records(tiny, "trainval")
    batch = shard_batch(next(make_train_iterator(tiny, records)), mesh)
    history = []
    for _ in range(40):
        state, metrics = step(state, batch)
        history.append(jax.device_get(metrics))
    first = {k: np.mean([h[k] for h in history[:3]]) for k in history[0]}
    last = {k: np.mean([h[k] for h in history[-3:]]) for k in history[0]}
    assert last["loss"] < 0.7 * first["loss"], (first, last)
    for k in ("rpn_cls", "rcnn_cls", "grasp_cls", "relation"):
        assert last[k] < first[k], (k, first[k], last[k])


def test_init_state_matches_an_optimised_compile_of_the_initialisers(tiny):
    # init_state compiles the initialisers without LLVM optimisation on XLA:CPU; the values are
    # those of an optimised compile of model.init (level 3, XLA's default, which the tests'
    # XLA_FLAGS would otherwise lower to 0) up to the last bit, and the same on every call.
    # The optimised reference is compiled for one leaf of each kind (leaf name, rank, top-level
    # module: 25 of the tiny config's 85), a third of the whole init's compile time; flax draws
    # each module's values from its own key, so they are the values of the whole init.
    model = build_model(tiny)
    state, _ = init_state(tiny, model)
    k_init, k_fwd, _ = jax.random.split(jax.random.PRNGKey(tiny.seed), 3)
    args = (k_init, dummy_batch(tiny, 1), k_fwd)
    init = functools.partial(model.init, method=MultiTaskNet.train_outputs)
    paths = jax.tree_util.tree_flatten_with_path(state.params)[0]
    first_of_kind = {}
    for i, (path, leaf) in enumerate(paths):
        first_of_kind.setdefault((str(path[0]), str(path[-1]), leaf.ndim), i)
    picked = sorted(first_of_kind.values())
    assert len(paths) > 20 and len(picked) >= 10

    def picked_params(*a):
        leaves = jax.tree.leaves(init(*a)["params"])
        return [leaves[i] for i in picked]

    ref_leaves = jax.jit(picked_params).lower(*args).compile(
        compiler_options={"xla_backend_optimization_level": 3})(*args)
    leaves = jax.tree.leaves(state.params)
    for i, b in zip(picked, ref_leaves, strict=True):
        np.testing.assert_allclose(np.asarray(leaves[i]), np.asarray(b), rtol=1e-6, atol=1e-7,
                                   err_msg=jax.tree_util.keystr(paths[i][0]))
    assert any(float(np.std(np.asarray(a))) > 0 for a in leaves)      # random, not all zeros
    again, _ = init_state(tiny, model)
    for a, b in zip(leaves, jax.tree.leaves(again.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a in jax.tree.leaves(state.opt_state):     # the optimizer's state starts at zero
        assert not np.any(np.asarray(a))


def test_rpn_allowed_border_trains_the_anchor_shapes_that_never_fit_inside(tiny):
    """On the 96 x 96 canvas the 128 px anchors (scale 8) never lie inside the image. With
    ``rpn.allowed_border = 0`` (the paper's rule) their RPN scores get no gradient at all; with
    a negative border every anchor is labelled, so they do (here: as background)."""
    r = tiny.model.rpn
    r.scales = (2, 8)
    r.ratios = (0.5, 1.0, 2.0)
    h, w = tiny.data.canvas
    na = len(r.scales) * len(r.ratios)
    anchors = rpn_anchors(h // 16, w // 16, stride=16, scales=r.scales, ratios=r.ratios)
    inside = ((anchors[:, 0] >= 0) & (anchors[:, 1] >= 0) & (anchors[:, 2] <= w)
              & (anchors[:, 3] <= h)).reshape(-1, na)
    never = ~inside.any(axis=0)
    assert never.sum() == 3 and inside[:, ~never].any(axis=0).all()

    batch = next(make_train_iterator(tiny, load_records(tiny, "trainval")))
    state, _ = init_state(tiny, build_model(tiny))

    def rpn_cls_bias_grad(border):
        cfg = tiny.copy_and_resolve_references()
        cfg.model.rpn.allowed_border = border
        model = build_model(cfg)

        def rpn_cls(params):
            out = model.apply({"params": params, "frozen": state.frozen}, batch,
                              jax.random.key(0), False, method=MultiTaskNet.train_outputs)
            return compute_losses(out, cfg)[1]["rpn_cls"]

        return np.asarray(jax.jit(jax.grad(rpn_cls))(state.params)["rpn"]["cls"]["bias"])

    grads = {border: rpn_cls_bias_grad(border) for border in (0.0, -1.0)}
    np.testing.assert_array_equal(grads[0.0][never], 0.0)
    assert (grads[0.0][~never] != 0).all()
    assert (grads[-1.0] != 0).all()
    # labelled as background (IoU < 0.3 with every object): the gradient raises no score
    assert (grads[-1.0][never] > 0).all()
