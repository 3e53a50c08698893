"""Model construction, state initialisation, the total loss and the jitted train step.

The train step is one ``jax.jit`` over a 1-D data-parallel mesh (axis ``"data"``) of all
devices: the batch is sharded along its first axis, the train state replicated; the state is
donated. Gradients are averaged across devices by XLA (the loss is a mean over the global
batch). Several processes (``mtgrasp_jax.distributed``, docs/distributed.md): each feeds its
rows of the global batch (``shard_batch``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mtgrasp_jax.model.network import MultiTaskNet, TrainOutputs, build_model
from mtgrasp_jax.training.optimizer import make_optimizer
from mtgrasp_jax.training.state import TrainState

LOSS_TERMS = ("rpn_cls", "rpn_box", "rcnn_cls", "rcnn_box", "grasp_cls", "grasp_reg",
              "relation")
# only in the online steps of configs with model.dedup
OPTIONAL_LOSS_TERMS = ("dedup",)


def dummy_batch(config, batch_size: int | None = None) -> dict:
    """A zero batch with the exact shapes and dtypes of ``data/record.py`` (for init/shapes)."""
    b = batch_size or config.train.batch_size
    h, w = config.data.canvas
    m, g = config.data.max_objects, config.data.max_grasps
    return dict(
        image=np.zeros((b, h, w, 3), np.float32),
        image_size=np.tile(np.array([[h, w]], np.int32), (b, 1)),
        scale=np.ones((b,), np.float32),
        boxes=np.tile(np.array([10.0, 10.0, 60.0, 60.0], np.float32), (b, m, 1)),
        classes=np.ones((b, m), np.int32),
        object_valid=np.zeros((b, m), bool),
        relations=np.full((b, m, m), 2, np.int32),
        grasps=np.tile(np.array([35.0, 35.0, 20.0, 10.0, 0.0], np.float32), (b, g, 1)),
        grasp_owner=np.zeros((b, g), np.int32),
        grasp_valid=np.zeros((b, g), bool),
        index=np.zeros((b,), np.int32),
    )


def init_state(config, model=None, key=None, restoring: bool = False
               ) -> tuple[TrainState, object]:
    """Initialise parameters (random; plus the backbone weights file if configured) and the
    optimizer. Returns (state, optimizer). ``restoring``: the state's structure for a checkpoint
    that holds every weight (no warning about a missing backbone weights file)."""
    model = model or build_model(config)
    key = jax.random.PRNGKey(config.seed) if key is None else key
    k_init, k_fwd, k_state = jax.random.split(key, 3)
    batch = dummy_batch(config, 1)
    init = jax.jit(functools.partial(model.init, method=MultiTaskNet.train_outputs))
    variables = _compile_once(init, k_init, batch, k_fwd)(k_init, batch, k_fwd)
    params, frozen = variables["params"], variables.get("frozen", {})
    if (not restoring and not config.model.backbone_weights
            and config.model.backbone.norm == "frozen_bn"):
        import logging

        logging.getLogger(__name__).warning(
            "model.backbone.norm='frozen_bn' without model.backbone_weights: the backbone starts "
            "unnormalised (identity BatchNorm) and a deep ResNet trained from scratch this way "
            "diverges; give --config.model.backbone_weights=FILE (the paper) or train from "
            "scratch with --config.model.backbone.norm=group")
    if config.model.backbone_weights:
        if config.model.backbone.norm != "frozen_bn":
            raise ValueError("model.backbone_weights needs model.backbone.norm='frozen_bn' (the "
                             f"converted BatchNorm statistics), got {config.model.backbone.norm!r}")
        from mtgrasp_jax.weights.apply import apply_pretrained_to_network

        params, frozen = apply_pretrained_to_network(params, frozen,
                                                     config.model.backbone_weights,
                                                     config.model.backbone)
    tx = make_optimizer(params, config.train, config.model.backbone.frozen_stages)
    opt_state = _compile_once(jax.jit(tx.init), params)(params)
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, frozen=frozen,
                       opt_state=opt_state, rng=k_state)
    return state, tx


def _compile_once(fn, *args):
    """Compile the jitted ``fn`` for ``args``, for a computation that runs once (the random
    initialisers, the optimizer's zero state).

    On XLA:CPU its LLVM code is built without optimisation (``xla_backend_optimization_level``
    0): the initialisers' threefry and ``erf_inv`` code compiles several times faster and runs
    slower, which for code that runs once is a net gain (``docs/experiments.md`` has the
    timings). Floating-point results may differ in the last bit from an optimised compile (no
    fast-math either way). Under a transformation (``jax.eval_shape(init_state)`` for the
    shapes) it is ``fn`` itself.
    """
    if (jax.default_backend() != "cpu"
            or any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args))):
        return fn
    return fn.lower(*args).compile(compiler_options={"xla_backend_optimization_level": 0})


def place_state(state: TrainState, mesh: Mesh) -> TrainState:
    """Replicate the state over the mesh (the sharding the train step keeps it in)."""
    return jax.device_put(state, NamedSharding(mesh, PartitionSpec()))


def compute_losses(out: TrainOutputs, config) -> tuple[jax.Array, dict]:
    """Total loss L_O + lambda L_G + beta L_R (+ the dedup weight times its loss, when
    ``model.dedup`` trains) and its terms (dict of scalars): the stages' loss terms of
    ``MultiTaskNet.train_outputs`` (``perception/``, ``reasoning/``) with the weights of
    ``config.loss``."""
    lc = config.loss
    r, d, g = out.rpn, out.detection, out.grasp
    rel = out.relation.relation
    terms = dict(rpn_cls=r.cls, rpn_box=r.box, rcnn_cls=d.cls, rcnn_box=d.box,
                 grasp_cls=g.cls, grasp_reg=g.reg, relation=rel)
    total = (r.cls + r.box + d.cls + d.box
             + lc.grasp_weight * (g.cls + g.reg) + lc.relation_weight * rel)
    if out.dedup is not None:  # model.dedup, online phase
        terms["dedup"] = out.dedup.dedup
        total = total + lc.dedup_weight * out.dedup.dedup
    return total, terms


def make_mesh(devices=None) -> Mesh:
    devices = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devices.reshape(-1), ("data",))


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Place a host batch (this process's share) as global arrays sharded along axis 0."""
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
            for k, v in batch.items()}


def make_train_step(config, model, tx, mesh: Mesh, online_relations: bool = False):
    """The jitted, donated, data-parallel train step: (state, batch) -> (state, metrics).

    metrics: ``loss`` (total), every term of ``LOSS_TERMS``, ``lr``-free scalars plus
    ``grad_norm`` and ``num_proposals``; all replicated scalars.
    """
    replicated = NamedSharding(mesh, PartitionSpec())
    data = NamedSharding(mesh, PartitionSpec("data"))

    def loss_fn(params, frozen, batch, key):
        # "frozen" is mutable: the relation MLP's BatchNorm1d moves its running statistics
        # (layers/batch_norm.py); every other statistic comes back unchanged.
        out, updated = model.apply({"params": params, "frozen": frozen}, batch, key,
                                   online_relations, method=MultiTaskNet.train_outputs,
                                   mutable=["frozen"])
        total, terms = compute_losses(out, config)
        aux = dict(terms, num_proposals=jnp.mean(out.num_proposals))
        return total, (aux, updated.get("frozen", frozen))

    def step(state: TrainState, batch):
        key = jax.random.fold_in(state.rng, state.step)
        (total, (aux, frozen)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.frozen, batch, key)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = jax.tree_util.tree_map(lambda p, u: p + u, state.params, updates)
        new = state.replace(step=state.step + 1, params=params, frozen=frozen,
                            opt_state=opt_state)
        metrics = dict(aux, loss=total, grad_norm=_global_norm(grads))
        return new, metrics

    return jax.jit(step, in_shardings=(replicated, data), out_shardings=(replicated, replicated),
                   donate_argnums=(0,))


def _global_norm(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))
