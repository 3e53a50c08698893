"""Check the ONNX graphs against the Flax model: the JAX outputs for a graph's inputs, random
inputs of each graph, an onnxruntime session and the comparison of the two
(``docs/onnx.md``)."""

from __future__ import annotations

import numpy as np

from mtgrasp_jax.onnx.parts import PIXEL_CHANNELS, relation_input_names

DEDUP_INPUTS = ("pooled_detections", "pair_geometry", "first", "second")


def jax_reference(model, variables, name: str, feeds: dict) -> dict:
    """The Flax model's outputs for the inputs of ONNX graph ``name`` (dict of NumPy arrays).

    The relation head is ``OP2L.logits`` itself (one image: B = 1)."""
    import jax
    import jax.numpy as jnp

    def backbone_rpn(m, image):
        f = m.extract(image)
        logits, deltas = m.rpn(f)
        return dict(features=f.astype(jnp.float32), rpn_logits=logits, rpn_deltas=deltas)

    def heads(m, pooled):
        cls, box = m.objects.heads(pooled)
        gd, gl = m.grasp.grasp_head(pooled)
        return dict(cls_logits=cls, box_deltas=box, grasp_deltas=gd, grasp_logits=gl)

    def relation(v, kw):
        logits = model.apply(v, method=lambda m, **a: m.relation.logits(**a), **kw)
        return dict(relation_logits=logits[0])

    def dedup(m, pooled_detections, pair_geometry, first, second):
        # DuplicateHead on (1, K, K, G) with the P pairs' rows in place, read back per pair.
        k = pooled_detections.shape[0]
        geo = jnp.zeros((1, k, k, pair_geometry.shape[-1])).at[0, first, second].set(
            pair_geometry)
        logits = m.dedup.dedup_head(pooled_detections[None], geo)
        return dict(duplicate_logits=logits[0, first, second])

    def applied(fn):
        return lambda v, kw: model.apply(v, method=fn, **kw)

    fns = {"backbone_rpn": (applied(backbone_rpn), ("image",)),
           "object_grasp_heads": (applied(heads), ("pooled",)),
           "relation_head": (relation, relation_input_names(model)),
           "dedup_head": (applied(dedup), DEDUP_INPUTS)}
    fn, names = fns[name]
    kwargs = {k: jnp.asarray(feeds[k]) for k in names}  # by name: the optional inputs vary
    out = jax.jit(fn)(variables, kwargs)
    return {k: np.asarray(v) for k, v in jax.device_get(out).items()}


def max_relative_difference(got: np.ndarray, want: np.ndarray) -> float:
    """max |got - want| / max(max |want|, 1e-6): the error relative to the output's scale."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if got.shape != want.shape:
        raise ValueError(f"shape {got.shape} != {want.shape}")
    if want.size == 0:
        return 0.0
    return float(np.max(np.abs(got - want)) / max(float(np.max(np.abs(want))), 1e-6))


def random_feeds(model, name: str, rng: np.random.Generator, r: int = 3, d: int = 3) -> dict:
    """Random inputs of graph ``name`` (a canvas in 0..255; pooled features ReLU-like; box
    masks uniform in [0, 1]; pixel crops N(0, 1), like a normalised image, with the coverage
    masks of two random overlapping boxes in their union box). ``r`` RoIs, ``d`` objects
    (relations: their d (d - 1) ordered pairs; dedup: their pairs i < j)."""
    from mtgrasp_jax.geometry.boxes import box_coverage_grid, union_box
    from mtgrasp_jax.model.network import backbone_channels
    from mtgrasp_jax.reasoning.relation import ordered_pairs

    gs = int(model.cfg.roi.pool_size)
    c4, _ = backbone_channels(model.cfg.backbone)

    def pooled(n):
        return np.maximum(rng.normal(0.0, 1.0, (n, gs, gs, c4)), 0.0).astype(np.float32)

    if name == "backbone_rpn":
        hc, wc = model.canvas
        return {"image": rng.uniform(0, 255, (1, hc, wc, 3)).astype(np.float32)}
    if name == "object_grasp_heads":
        return {"pooled": pooled(r)}
    if name == "dedup_head":  # the pairs i < j of d detections, their real geometry
        from mtgrasp_jax.perception.dedup import pair_geometry

        first, second = np.triu_indices(d, 1)
        xy = rng.uniform(0, 60, (1, d, 2))
        boxes = np.concatenate([xy, xy + rng.uniform(10, 50, (1, d, 2))], -1)
        geo = pair_geometry(boxes, rng.uniform(0.3, 1, (1, d)),
                            rng.integers(1, model.num_classes, (1, d)), model.num_classes, xp=np)
        return {"pooled_detections": pooled(d), "pair_geometry": geo[0, first, second],
                "first": first.astype(np.int64), "second": second.astype(np.int64)}
    if name != "relation_head":
        raise KeyError(f"no ONNX graph {name!r}")
    first, second = ordered_pairs(d)
    feeds = {"pooled_objects": pooled(d), "pooled_unions": pooled(len(first)),
             "first": first.astype(np.int64), "second": second.astype(np.int64)}
    if "union_masks" in relation_input_names(model):
        feeds["union_masks"] = rng.uniform(0, 1, (len(first), gs, gs, 2)).astype(np.float32)
    if "pair_pixels" in relation_input_names(model):
        p, s = len(first), int(model.cfg.relation.pixel_size)
        xy = rng.uniform(0, 40, (p, 2, 2))
        b = np.concatenate([xy, xy + rng.uniform(10, 40, (p, 2, 2))], -1)  # (P, 2, 4)
        b1, b2 = b[:, 0], b[:, 1]
        u = union_box(b1, b2, xp=np)
        masks = np.stack([box_coverage_grid(b1, u, s, xp=np),
                          box_coverage_grid(b2, u, s, xp=np)], axis=-1)
        crops = rng.normal(0.0, 1.0, (p, s, s, PIXEL_CHANNELS))
        feeds["pair_pixels"] = np.concatenate([crops, masks], -1).astype(np.float32)
    return feeds


def onnxruntime_session(proto):
    """An onnxruntime CPU session of an ``onnx.ModelProto``."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(proto.SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])


def compare_with_onnxruntime(model, variables, protos: dict, feeds: dict | None = None,
                             seed: int = 0) -> dict:
    """Run each graph in onnxruntime and in JAX on the same (random unless given) inputs.

    Returns ``{graph: {output: max relative difference}}`` (:func:`max_relative_difference`).
    """
    rng = np.random.default_rng(seed)
    result = {}
    for name, proto in protos.items():
        f = (feeds or {}).get(name) or random_feeds(model, name, rng)
        sess = onnxruntime_session(proto)
        names = [o.name for o in sess.get_outputs()]
        got = dict(zip(names, sess.run(names, f), strict=True))
        want = jax_reference(model, variables, name, f)
        result[name] = {k: max_relative_difference(got[k], want[k]) for k in names}
    return result
