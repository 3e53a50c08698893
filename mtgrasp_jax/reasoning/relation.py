"""OP2L (the paper's reasoning part, :class:`OP2L`): ordered object pairs, their pooling,
the o1 / o2 / union branches (and the synthetic default's pair cues), the head, targets, loss
and the reading of a pair's two directions.

For D object slots the head scores every ordered pair (i, j), i != j (``ordered_pairs``:
row-major, P = D (D - 1)), from three feature vectors: o1's, o2's and their union box's.
Labels are ``labels`` ids, for (o1, o2): PARENT (o2 lies on o1), CHILD (o1 lies on o2), NONE
(``docs/conventions.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.geometry import boxes as box_ops
from mtgrasp_jax.geometry.matching import best_iou_match, max_iou_any_class_match
from mtgrasp_jax.labels import MIRROR_INDEX, NONE, NUM_RELATIONS, combine_directions
from mtgrasp_jax.layers.batch_norm import MaskedBatchNorm
from mtgrasp_jax.layers.pooling import RoIPooler
from mtgrasp_jax.layers.roi_mlp import RoIBranch
from mtgrasp_jax.ops.loss_terms import safe_div, softmax_cross_entropy
from mtgrasp_jax.perception.detection import Detections
from mtgrasp_jax.reasoning import pair_cues

_normal = nn.initializers.normal


def ordered_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Static index arrays (first, second) of all ordered pairs (i, j), i != j, of n slots."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    keep = i != j
    return i[keep].astype(np.int32), j[keep].astype(np.int32)


def pairs_to_matrix(values, n: int, fill=0.0):
    """(B, n(n-1), ...) values on ``ordered_pairs(n)`` -> (B, n, n, ...) with ``fill`` on the
    diagonal."""
    pi, pj = ordered_pairs(n)
    shape = values.shape[:1] + (n, n) + values.shape[2:]
    out = jnp.full(shape, fill, values.dtype)
    return out.at[:, pi, pj].set(values)


MLP_NORMS = ("none", "batch_norm")   # model.relation.mlp_norm
# model.relation.online_source: the online pairs' detections, from the training sample's RoIs
# ("sampled_rois", ground-truth boxes included) or, as the authors' code, from the first
# model.relation.online_proposals RPN proposals ("proposals"; model/network.py).
ONLINE_SOURCES = ("sampled_rois", "proposals")
# model.relation.online_match: how an online detection finds its GT object
# (relation_targets_for_detections): "same_class_iou" (geometry.matching.best_iou_match, IoU
# >= 0.5) or the authors' "max_iou_any_class" (geometry.matching.max_iou_any_class_match).
ONLINE_MATCHES = ("same_class_iou", "max_iou_any_class")
SAME_CLASS_IOU = 0.5   # "same_class_iou"'s lowest matching IoU


class RelationHead(nn.Module):
    """OP2L classifier: concatenated (o1, o2, union) features (..., 3*F) -> MLP -> (..., 3)
    logits.

    ``norm = "none"``: fc -> ReLU per hidden layer, He-initialised (with N(0, 0.01) hidden
    layers, as for a final classifier, and no normalisation, the gradient reaching the o1 / o2 /
    union branches shrinks by about 0.01 * sqrt(width) per layer, and the branches hardly learn).
    ``norm = "batch_norm"`` (the authors'): fc -> BatchNorm1d -> ReLU, N(0, 0.01) fc layers
    (the BatchNorm undoes their scale); the BatchNorm (``MaskedBatchNorm``) trains on the valid
    pairs' statistics (``valid``, the pair mask, shaped like the features without their last
    axis) when ``train``. The last layer is N(0, 0.01) either way; biases start at 0.
    """

    hidden: Sequence[int] = (2048, 2048)
    norm: str = "none"

    @nn.compact
    def __call__(self, f1, f2, fu, valid=None, train: bool = False):
        x = jnp.concatenate([f1, f2, fu], axis=-1).astype(jnp.float32)
        init = _normal(0.01) if self.norm == "batch_norm" else nn.initializers.he_normal()
        for i, h in enumerate(self.hidden):
            x = nn.Dense(h, kernel_init=init, name=f"fc{i}")(x)
            if self.norm == "batch_norm":
                x = MaskedBatchNorm(name=f"bn{i}")(x, valid, train)
            x = nn.relu(x)
        return nn.Dense(NUM_RELATIONS, kernel_init=_normal(0.01), name="cls")(x)


# --------------------------------------------------------------------------------------------
# targets


def relation_targets(gt_relations, gt_valid):
    """Relation labels of all ordered pairs of GT objects.

    Args:
      gt_relations: (B, M, M) int32 ``labels`` ids (PARENT, CHILD, NONE) of the pair (i, j).
      gt_valid: (B, M) bool.
    Returns:
      labels: (B, M, M) int32 (NONE on invalid pairs);
      pair_valid: (B, M, M) bool ``valid[i] & valid[j] & (i != j)``.
    """
    v = jnp.asarray(gt_valid, bool)
    m = v.shape[-1]
    pair_valid = v[:, :, None] & v[:, None, :] & ~jnp.eye(m, dtype=bool)[None]
    labels = jnp.where(pair_valid, jnp.asarray(gt_relations, jnp.int32), NONE)
    return labels.astype(jnp.int32), pair_valid


def relation_targets_for_detections(det_boxes, det_classes, det_valid, gt_boxes, gt_classes,
                                    gt_valid, gt_relations, match: str = "same_class_iou"):
    """Relation labels of ordered pairs of an image's own detections (online training pairs).

    ``match`` (``ONLINE_MATCHES``): ``"same_class_iou"``: each detection is matched to its
    max-IoU same-class GT when that IoU is ``>= SAME_CLASS_IOU`` (0.5)
    (``geometry.matching.best_iou_match``, many-to-one); ``"max_iou_any_class"`` (the authors'):
    to its max-IoU valid GT of any class, the first of ties, without a threshold
    (``geometry.matching.max_iou_any_class_match``; ``det_classes`` unused). A pair (i, j) of
    detections is valid when both are matched and to two DIFFERENT GT objects; it then gets the
    label of that GT pair. All other pairs (unmatched detections, i == j, and two detections of
    the same GT object) are invalid: they are left out of the loss rather than labelled NONE,
    because the relation of an object with a duplicate of itself is undefined and a NONE label
    would teach the head that overlapping copies have no relation.

    Args: det_boxes: (B, D, 4); det_classes: (B, D) int32; det_valid: (B, D) bool; gt_boxes:
      (B, M, 4); gt_classes: (B, M); gt_valid: (B, M); gt_relations: (B, M, M) int32.
    Returns: labels (B, D, D) int32 (NONE on invalid pairs), pair_valid (B, D, D) bool.
    """
    iou = box_ops.pairwise_iou(jnp.asarray(det_boxes, jnp.float32),
                               jnp.asarray(gt_boxes, jnp.float32),
                               jnp.asarray(det_valid, bool), jnp.asarray(gt_valid, bool), xp=jnp)
    if match == "max_iou_any_class":
        matched_gt, matched = max_iou_any_class_match(iou, det_valid, gt_valid, xp=jnp)
    elif match == "same_class_iou":
        matched_gt, matched = best_iou_match(iou, det_classes, gt_classes, det_valid, gt_valid,
                                             SAME_CLASS_IOU, xp=jnp)
    else:
        raise ValueError(f"match must be one of {ONLINE_MATCHES}, got {match!r}")
    gi = matched_gt[:, :, None]
    gj = matched_gt[:, None, :]
    pair_valid = matched[:, :, None] & matched[:, None, :] & (gi != gj)
    rel = jnp.asarray(gt_relations, jnp.int32)
    labels = jax.vmap(lambda r, a, b: r[a, b])(rel, jnp.broadcast_to(gi, pair_valid.shape),
                                               jnp.broadcast_to(gj, pair_valid.shape))
    labels = jnp.where(pair_valid, labels, NONE).astype(jnp.int32)
    return labels, pair_valid


# --------------------------------------------------------------------------------------------
# loss


def relation_loss(logits, labels, pair_valid):
    """Mean cross-entropy over the valid ordered pairs (0 when there are none).

    Args: logits: (B, D, D, 3) (``labels`` ids PARENT, CHILD, NONE); labels: (B, D, D) int32;
      pair_valid: (B, D, D) bool.
    """
    ce = softmax_cross_entropy(logits, labels)
    return safe_div(jnp.sum(jnp.where(pair_valid, ce, 0.0)), jnp.sum(pair_valid))


# --------------------------------------------------------------------------------------------
# reading a pair at test


def class_major_directions(probs, classes, scores):
    """The authors' reading of a pair: probs (B, D, D, 3) of every ordered pair (i, j) ->
    (B, D, D, 3) where the pair keeps only the direction (i, j) with i first in class-major
    order (class index ascending, then score descending, then slot), and (j, i) is its mirror
    (PARENT <-> CHILD). classes, scores (B, D)."""
    ci, cj = classes[:, :, None], classes[:, None, :]
    si, sj = scores[:, :, None], scores[:, None, :]
    d = classes.shape[1]
    slot = jnp.arange(d)
    first = (ci < cj) | ((ci == cj) & ((si > sj) | ((si == sj) & (slot[:, None] < slot[None]))))
    mirrored = jnp.swapaxes(probs, 1, 2)[..., list(MIRROR_INDEX)]
    return jnp.where(first[..., None], probs, mirrored)


# --------------------------------------------------------------------------------------------
# the stage


class RelationLoss(NamedTuple):
    """OP2L's loss term ``relation`` (the ground-truth pairs' and, online, the detection pairs'
    cross-entropy, averaged over both sets' valid pairs), with the pair masks it counted:
    pair_valid (B, P) and online_pair_valid (B, P) or None (offline)."""

    relation: jax.Array
    pair_valid: jax.Array
    online_pair_valid: jax.Array | None


class PairCues(NamedTuple):
    """The synthetic default's pair cues (``reasoning/pair_cues.py``): ``box_masks`` (the
    union branch gets the two box masks as channels), ``region_stats`` (embed, dims) or None,
    the pixel branch's crop size (0: off), widths, embed and dims, and the image style its
    crops are normalised for."""

    box_masks: bool
    region: tuple[int, tuple[int, ...]] | None
    pixel_size: int
    pixel_widths: tuple[int, ...]
    pixel_embed: int
    pixel_dims: tuple[int, ...]
    image_style: str

    @classmethod
    def from_config(cls, model_cfg) -> PairCues:
        rel = model_cfg.relation
        region = (rel.region_embed, tuple(rel.region_dims)) if rel.region_stats else None
        return cls(bool(rel.box_masks), region, int(rel.pixel_size), tuple(rel.pixel_widths),
                   rel.pixel_embed, tuple(rel.pixel_dims), model_cfg.backbone.style)

    @property
    def needs_masks(self) -> bool:
        return self.box_masks or self.region is not None


class OP2L(nn.Module):
    """The relation stage on D object slots: pair pooling (``pooler``), the o1 / o2 / union
    branches (``rel_conv5_*`` or ``rel_mlp_*``), the pair cues (``rel_region``,
    ``rel_pixels``), :class:`RelationHead` (``relation_head``), all in the network's scope;
    targets, loss and the reading of both directions (``test.relation_directions``). Built by
    :meth:`from_config`."""

    branch: RoIBranch
    pooler: RoIPooler
    cues: PairCues
    hidden: tuple[int, ...]
    mlp_norm: str
    max_objects: int            # D
    score_threshold: float      # a detection's score to take part
    directions: str             # "averaged" | "class_major"
    online_source: str = "sampled_rois"     # ONLINE_SOURCES
    online_proposals: int = 300             # with "proposals": the first this many
    online_match: str = "same_class_iou"    # ONLINE_MATCHES

    @classmethod
    def from_config(cls, model_cfg) -> OP2L:
        rel = model_cfg.relation
        branch = RoIBranch.from_config(rel.head, rel.mlp_dims, model_cfg.backbone,
                                       jnp.dtype(model_cfg.dtype))
        return cls(branch=branch, pooler=RoIPooler.for_relations(model_cfg),
                   cues=PairCues.from_config(model_cfg), hidden=tuple(rel.hidden),
                   mlp_norm=rel.mlp_norm, max_objects=int(rel.max_objects),
                   score_threshold=rel.score_threshold,
                   directions=model_cfg.test.relation_directions,
                   online_source=rel.online_source,
                   online_proposals=int(rel.online_proposals),
                   online_match=rel.online_match)

    def setup(self):
        self.o1 = self.branch.build("rel", "_o1")
        self.o2 = self.branch.build("rel", "_o2")
        self.union = self.branch.build("rel", "_union")
        cues = self.cues
        self.region = (pair_cues.RegionStatsBranch(*cues.region, name="rel_region")
                       if cues.region is not None else None)
        self.pixels = (pair_cues.PairPixelBranch(widths=cues.pixel_widths,
                                                 embed=cues.pixel_embed, dims=cues.pixel_dims,
                                                 name="rel_pixels")
                       if cues.pixel_size else None)
        self.relation_head = RelationHead(hidden=self.hidden, norm=self.mlp_norm)

    def branches(self):
        """The feature branches in the order of the head's input, each (module, pick):
        "first" / "second" pick a pair's o1 / o2 from the per-object vectors, None: the union
        branch, per pair. (The ONNX graph walks this list and :meth:`union_cues`.)"""
        return (self.o1, "first"), (self.o2, "second"), (self.union, None)

    def union_cues(self):
        """The per-pair vectors joined to the union vector, in order: (module, input) for the
        region statistics ("unions": the union RoIs and masks) and the pixel branch
        ("pixels"), those the config has."""
        cues = ((self.region, "unions"), (self.pixels, "pixels"))
        return tuple((m, what) for m, what in cues if m is not None)

    def logits(self, pooled_objects, pooled_unions, first, second, union_masks=None,
               pair_pixels=None, pair_valid=None, train: bool = False):
        """The head's composition on pooled features (the ONNX exporter's verification calls
        it too).

        pooled_objects (B*D, g, g, C4) image-major; pooled_unions (B*P, g, g, C4) of the union
        boxes of the P pairs (first[p], second[p]) of each image, first / second (P,) int
        indices into the D slots; union_masks (B*P, g, g, 2) (``pair_cues.union_masks``, with
        box masks or region statistics); pair_pixels (B*P, s, s, 5)
        (``pair_cues.union_pixels``, with the pixel branch) -> logits (B, P, 3). pair_valid
        (B, P) and train: the relation MLP's BatchNorm in training (``RelationHead``).

        The union vector is the union branch's (with the masks as extra channels under
        ``box_masks``), then :meth:`union_cues`' vectors.
        """
        p = first.shape[0]
        b = pooled_unions.shape[0] // p
        d = pooled_objects.shape[0] // b
        units = pooled_unions
        if self.cues.box_masks:
            units = jnp.concatenate([pooled_unions, union_masks.astype(pooled_unions.dtype)],
                                    axis=-1)
        picks = {"first": first, "second": second}
        vectors = []
        for module, pick in self.branches():
            if pick is None:
                vectors.append(module(units).reshape(b, p, -1))
            else:
                vectors.append(module(pooled_objects).reshape(b, d, -1)[:, picks[pick]])
        f1, f2, fu = vectors
        for module, what in self.union_cues():
            v = module(pooled_unions, union_masks) if what == "unions" else module(pair_pixels)
            fu = jnp.concatenate([fu, v.reshape(b, p, -1)], axis=-1)
        return self.relation_head(f1, f2, fu, pair_valid, train)

    def pair_logits(self, features, boxes, first, second, images, pair_valid=None,
                    train: bool = False):
        """OP2L on the given ordered pairs (first[p], second[p]) of the D boxes (B, D, 4):
        pools the boxes and the pairs' union boxes and runs :meth:`logits` -> (B, P, 3).
        first / second: static (P,) int arrays; images (B, Hc, Wc, 3) RGB 0..255 (read only
        by the pixel branch)."""
        cues = self.cues
        pooled = self.pooler(features, boxes)
        union = box_ops.union_box(boxes[:, first], boxes[:, second], xp=jnp)
        pooled_u = self.pooler(features, union)
        masks = pixels = None
        if cues.needs_masks:
            masks = pair_cues.union_masks(boxes[:, first], boxes[:, second], union,
                                          pooled_u.shape[1])
        if cues.pixel_size:
            pixels = pair_cues.union_pixels(images, boxes[:, first], boxes[:, second], union,
                                            cues.pixel_size, cues.image_style)
        return self.logits(pooled, pooled_u, first, second, masks, pixels, pair_valid, train)

    def __call__(self, features, boxes, valid, images, train: bool = False):
        """OP2L on every ordered pair of the D object slots: features (B, h, w, C4), boxes
        (B, D, 4), valid (B, D) -> logits (B, D(D-1), 3) on ``ordered_pairs(D)``, pair_valid
        (B, D(D-1)). train: the relation MLP's BatchNorm normalises with the valid pairs'
        statistics."""
        pi, pj = ordered_pairs(boxes.shape[1])
        pair_valid = valid[:, pi] & valid[:, pj]
        return self.pair_logits(features, boxes, pi, pj, images, pair_valid, train), pair_valid

    def probabilities(self, features, images, boxes, valid):
        """Probabilities (B, D, D, 3) of boxes (B, D, 4), both directions averaged
        (``labels.combine_directions``), and pair_valid (B, D(D-1))."""
        logits, pair_valid = self(features, boxes, valid, images)
        probs = pairs_to_matrix(jax.nn.softmax(logits, -1), boxes.shape[1])
        return combine_directions(probs, xp=jnp), pair_valid

    def predict(self, features, images, det: Detections):
        """The relations of the first D detections above ``score_threshold``: probabilities
        (B, D, D, 3) (``directions``) and relation_valid (B, D, D)."""
        d = self.max_objects
        valid = det.valid[:, :d] & (det.scores[:, :d] > self.score_threshold)
        if self.directions == "class_major":
            logits, pair_valid = self(features, det.boxes[:, :d], valid, images)
            probs = class_major_directions(pairs_to_matrix(jax.nn.softmax(logits, -1), d),
                                           det.classes[:, :d], det.scores[:, :d])
        else:
            probs, pair_valid = self.probabilities(features, images, det.boxes[:, :d], valid)
        return probs, pairs_to_matrix(pair_valid, d, fill=False)

    def train(self, features, images, batch, online: Detections | None) -> RelationLoss:
        """The loss on the ground-truth objects' pairs and, with ``online`` detections (this
        step's own, D of them, ``online_source``), on their pairs too (labels of
        :func:`relation_targets_for_detections` under ``online_match``)."""
        d = self.max_objects
        pi, pj = ordered_pairs(d)
        labels, _ = relation_targets(batch["relations"][:, :d, :d], batch["object_valid"][:, :d])
        gt_boxes, gt_valid = batch["boxes"][:, :d], batch["object_valid"][:, :d]
        if online is None:
            logits, valid = self(features, gt_boxes, gt_valid, images, train=True)
            return RelationLoss(relation_loss(logits, labels[:, pi, pj], valid), valid, None)
        det_boxes = online.boxes
        on_labels, on_valid = relation_targets_for_detections(
            det_boxes, online.classes, online.valid, batch["boxes"], batch["classes"],
            batch["object_valid"], batch["relations"], match=self.online_match)
        if self.mlp_norm == "batch_norm":
            # One batch of both pair sets, as the authors' code has it: the relation MLP's
            # BatchNorm normalises with the valid pairs of both and moves its running
            # statistics once per step.
            (logits, logits2), (valid, valid2) = self._joint(
                features, (gt_boxes, det_boxes), (gt_valid, online.valid), images)
        else:
            # Without statistics in the head, one call per pair set computes the same.
            logits, valid = self(features, gt_boxes, gt_valid, images, train=True)
            logits2, valid2 = self(features, det_boxes, online.valid, images, train=True)
        valid2 = valid2 & on_valid[:, pi, pj]
        rel = relation_loss(logits, labels[:, pi, pj], valid)
        rel_on = relation_loss(logits2, on_labels[:, pi, pj], valid2)
        n_gt, n_on = jnp.sum(valid), jnp.sum(valid2)
        rel = (rel * n_gt + rel_on * n_on) / jnp.maximum(n_gt + n_on, 1)
        return RelationLoss(rel, valid, valid2)

    def _joint(self, features, boxes, valid, images):
        """:meth:`__call__` (train) on two sets of D boxes of each image in one batch.

        features (B, h, w, C4), images (B, Hc, Wc, 3); boxes: a pair of (B, D, 4), valid: a
        pair of (B, D) -> ((logits_a, logits_b), (pair_valid_a, pair_valid_b)), each (B, P, 3)
        / (B, P). The sets are interleaved per image ((2B, ...), image i's sets at rows 2i and
        2i + 1), so that under data parallelism each device keeps its own images' rows.
        """
        both = lambda a, b: jnp.stack([a, b], axis=1).reshape((-1,) + a.shape[1:])  # noqa: E731
        logits, pair_valid = self(jnp.repeat(features, 2, axis=0), both(*boxes), both(*valid),
                                  jnp.repeat(images, 2, axis=0), train=True)
        split = lambda x: tuple(jnp.moveaxis(x.reshape((-1, 2) + x.shape[1:]), 1, 0))  # noqa
        return split(logits), split(pair_valid)
