"""The multi-task network: it composes the backbone, perception and reasoning parts.

One Flax Linen module, ``MultiTaskNet``, with two entry points that are pure functions of
(variables, inputs):

* ``train_outputs(batch, key, online_relations)``: the training forward. It computes proposals,
  samples RoIs against the ground truth (inside the same trace: static shapes), runs every head
  and returns predictions next to their targets; ``training/step.py`` turns them into losses.
* ``predict(images, image_size)``: the inference forward on a fixed canvas: padded detections,
  each with its top-N grasps, and relation probabilities for ordered pairs of the confident
  detections.

The parts, each with its own targets, loss and decoding:

* backbone: ``model/resnet.py`` (ResNet to C4, stride 16; the conv5 RoI head);
* perception: ``perception/rpn.py``, ``perception/detection.py``, ``perception/grasp.py``
  (and ``perception/dedup.py``, the synthetic default's duplicate suppression);
* reasoning: ``reasoning/relation.py`` (OP2L) and ``reasoning/pair_cues.py`` (the synthetic
  default's extra pair cues).

All coordinates are CANVAS pixels, x1y1x2y2 boxes and (cx, cy, w, h, theta) grasps
(``docs/conventions.md``). Images are (B, Hc, Wc, 3) float32 RGB in [0, 255]; the backbone's
normalisation (``model/resnet.normalise_image``) happens here.

Variable collections: ``params`` (trainable, but the frozen stages are masked in the optimizer)
and ``frozen`` (BatchNorm statistics, never trained by gradient: the backbone's and the conv5
copies' FrozenBatchNorm and the grasp trunk's, fixed; the relation MLP's BatchNorm1d running
statistics, which the train step moves (``model/batch_norm.py``)).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax.geometry import boxes as box_ops
from mtgrasp_jax.labels import class_list_by_name, combine_directions
from mtgrasp_jax.model.options import check_model_config
from mtgrasp_jax.model.resnet import (
    FEATURE_STRIDE,
    ResNetC4,
    ResNetConv5Head,
    feature_size,
    normalise_image,
    out_channels,
)
from mtgrasp_jax.model.roi_mlp import RoIMLP
from mtgrasp_jax.ops.anchors import rpn_anchors, rpn_anchors_py_faster_rcnn
from mtgrasp_jax.ops.roi_align import roi_align_per_image
from mtgrasp_jax.ops.roi_align_avg import roi_align_avg_per_image
from mtgrasp_jax.ops.roi_pool import roi_pool_per_image
from mtgrasp_jax.perception import dedup, detection, grasp, rpn
from mtgrasp_jax.reasoning import pair_cues, relation
from mtgrasp_jax.reasoning.relation import class_major_directions, ordered_pairs, pairs_to_matrix


def backbone_channels(backbone_cfg) -> tuple[int, int]:
    """(C4, C5) of a ``model.backbone`` config, as the network builds them (``base_width``
    counts only with custom ``stage_sizes``)."""
    width = backbone_cfg.base_width if backbone_cfg.stage_sizes else None
    return out_channels(backbone_cfg.depth, width)


def build_model(config) -> MultiTaskNet:
    """The network of a whole config: its ``model`` section (frozen), the number of classes of
    ``data.classes`` (background included) and the ``data.canvas``."""
    import ml_collections

    return MultiTaskNet(cfg=ml_collections.FrozenConfigDict(config.model),
                        num_classes=len(class_list_by_name(config.data.classes)),
                        canvas=tuple(config.data.canvas))


class MultiTaskNet(nn.Module):
    """cfg: the ``model`` part of a config (a FrozenConfigDict); num_classes includes background;
    canvas: static (Hc, Wc)."""

    cfg: object
    num_classes: int
    canvas: tuple[int, int]

    def setup(self):
        c = self.cfg
        check_model_config(c)
        bb = c.backbone
        dtype = jnp.dtype(c.dtype)
        kw = dict(depth=bb.depth, style=bb.style, dtype=dtype, norm=bb.norm)
        if bb.stage_sizes:
            kw.update(stage_sizes=tuple(bb.stage_sizes), base_width=bb.base_width)
        self.backbone = ResNetC4(frozen_stages=tuple(bb.frozen_stages), stem_pool=bb.stem_pool,
                                 **kw)
        head_kw = dict(kw, stride=bb.conv5_stride)
        head_kw.pop("stage_sizes", None)
        if bb.stage_sizes:
            head_kw["num_blocks"] = bb.conv5_blocks
        # RoI feature branches: the paper's conv5 copies, or the synthetic default's MLPs.
        if c.roi.head == "conv5":
            self.obj_conv5 = ResNetConv5Head(**head_kw)
        else:
            self.obj_mlp = RoIMLP(dims=tuple(c.roi.mlp_dims))
        if c.relation.head == "conv5":
            self.rel_conv5_o1 = ResNetConv5Head(**head_kw)
            self.rel_conv5_o2 = ResNetConv5Head(**head_kw)
            self.rel_conv5_union = ResNetConv5Head(**head_kw)
        else:
            dims = tuple(c.relation.mlp_dims)
            self.rel_mlp_o1 = RoIMLP(dims=dims)
            self.rel_mlp_o2 = RoIMLP(dims=dims)
            self.rel_mlp_union = RoIMLP(dims=dims)
        rel = c.relation
        if rel.pixel_size:
            self.rel_pixels = pair_cues.PairPixelBranch(
                widths=tuple(rel.pixel_widths), embed=rel.pixel_embed,
                dims=tuple(rel.pixel_dims))
        if rel.region_stats:
            self.rel_region = pair_cues.RegionStatsBranch(embed=rel.region_embed,
                                                          dims=tuple(rel.region_dims))
        self.rpn = rpn.RPNHead(num_anchors=len(c.rpn.scales) * len(c.rpn.ratios),
                               hidden=c.rpn.hidden, dtype=dtype)
        self.object_head = detection.ObjectHead(self.num_classes)
        self.grasp_head = grasp.GraspHead(k=c.grasp.k, width=c.grasp.head_width,
                                          trunk_norm=c.grasp.trunk_norm, dtype=dtype)
        self.relation_head = relation.RelationHead(hidden=tuple(rel.hidden), norm=rel.mlp_norm)
        if c.dedup.enabled:
            self.dedup_head = dedup.DuplicateHead(obj_dim=c.dedup.obj_dim,
                                                  dims=tuple(c.dedup.dims))

    # ------------------------------------------------------------------ shared pieces
    def anchors(self) -> np.ndarray:
        """(h*w*A, 4) RPN anchors of the canvas (a NumPy constant)."""
        h, w = (feature_size(n, self.cfg.backbone.stem_pool) for n in self.canvas)
        r = self.cfg.rpn
        make = rpn_anchors_py_faster_rcnn if self.plus_one else rpn_anchors
        return make(h, w, stride=FEATURE_STRIDE, base_size=r.base_size, scales=tuple(r.scales),
                    ratios=tuple(r.ratios))

    @property
    def plus_one(self) -> bool:
        """Whether the box arithmetic is py-faster-rcnn's (``model.box_convention``)."""
        return self.cfg.box_convention == "py_faster_rcnn"

    def extract(self, images):
        """(B, Hc, Wc, 3) RGB 0..255 -> C4 features (B, Hc/16, Wc/16, C4)."""
        x = normalise_image(images, self.cfg.backbone.style, xp=jnp)
        return self.backbone(x.astype(jnp.dtype(self.cfg.dtype)))

    def pool(self, features, boxes):
        """Pool ``boxes`` (B, N, 4) canvas pixels from features (B, h, w, C) -> (B * N, g, g, C),
        image-major: torchvision's RoIAlign (``roi.pool_mode = "align"``, with
        ``roi.sampling_ratio`` and ``roi.aligned``) or the authors' RoIAlignAvg ("align_avg",
        ``ops/roi_align_avg.py``)."""
        b, n = boxes.shape[:2]
        r = self.cfg.roi
        if r.pool_mode == "align_avg":
            pooled = roi_align_avg_per_image(features, boxes, output_size=r.pool_size,
                                             spatial_scale=1.0 / FEATURE_STRIDE)
        else:
            pooled = roi_align_per_image(features, boxes, output_size=r.pool_size,
                                         spatial_scale=1.0 / FEATURE_STRIDE,
                                         sampling_ratio=r.sampling_ratio, aligned=r.aligned)
        return pooled.reshape((b * n,) + pooled.shape[2:])

    def propose(self, rpn_logits, rpn_deltas, image_size, pre_nms, post_nms):
        """Proposals per image (``perception.rpn.propose``): (B, post_nms, 4), (B, post_nms)."""
        r = self.cfg.rpn
        return rpn.propose(rpn_logits, rpn_deltas, self.anchors(), image_size, pre_nms,
                           post_nms, r.nms_iou, r.min_size, plus_one=self.plus_one)

    def pool_pairs(self, features, boxes):
        """The relation branches' pooling of boxes (B, N, 4) -> (B * N, g, g, C): the object
        pooling (``relation.pool_mode = "roi"``) or the authors' caffe RoIPool ("pool",
        ``ops/roi_pool.py``)."""
        if self.cfg.relation.pool_mode != "pool":
            return self.pool(features, boxes)
        b, n = boxes.shape[:2]
        pooled = roi_pool_per_image(features, boxes, output_size=self.cfg.roi.pool_size,
                                    spatial_scale=1.0 / FEATURE_STRIDE)
        return pooled.reshape((b * n,) + pooled.shape[2:])

    def roi_vectors(self, branch: str, pooled):
        """Pooled RoIs (R, g, g, C4) -> feature vectors (R, F) of one branch ("obj", "rel_o1",
        "rel_o2", "rel_union"): its conv5 copy + spatial mean (the paper), or its ``RoIMLP``.
        (A union branch with ``relation.box_masks`` gets C4 + 2 channels.)"""
        kind = (self.cfg.roi if branch == "obj" else self.cfg.relation).head
        suffix = "" if branch == "obj" else branch[len("rel"):]
        prefix = "obj" if branch == "obj" else "rel"
        module = getattr(self, f"{prefix}_{kind}{suffix}")
        if kind == "conv5":
            return jnp.mean(module(pooled).astype(jnp.float32), axis=(1, 2))
        return module(pooled)

    def object_outputs(self, features, rois):
        """rois (B, R, 4) -> pooled (B, R, g, g, C4), logits (B, R, C), deltas (B, R, C, 4)."""
        b, n = rois.shape[:2]
        pooled = self.pool(features, rois)
        logits, deltas = self.object_head(self.roi_vectors("obj", pooled))
        return (pooled.reshape((b, n) + pooled.shape[1:]), logits.reshape(b, n, -1),
                deltas.reshape(b, n, self.num_classes, 4))

    def grasp_outputs(self, pooled):
        """pooled (B, F, g, g, C4) -> deltas (B, F, g*g*k, 5), logits (B, F, g*g*k, 2)."""
        b, f = pooled.shape[:2]
        deltas, logits = self.grasp_head(pooled.reshape((b * f,) + pooled.shape[2:]))
        return deltas.reshape(b, f, -1, 5), logits.reshape(b, f, -1, 2)

    def relation_outputs(self, features, boxes, valid, images, train: bool = False):
        """OP2L on every ordered pair of the D object slots.

        features (B, h, w, C4); boxes (B, D, 4), valid (B, D); images (B, Hc, Wc, 3) RGB 0..255
        (read only by the pixel branch) -> logits (B, D(D-1), 3) on ``ordered_pairs(D)``,
        pair_valid (B, D(D-1)). train: the relation MLP's BatchNorm (``relation.mlp_norm``)
        normalises with the valid pairs' statistics.
        """
        pi, pj = ordered_pairs(boxes.shape[1])
        pair_valid = valid[:, pi] & valid[:, pj]
        return self.pair_logits(features, boxes, pi, pj, images, pair_valid, train), pair_valid

    def pair_logits(self, features, boxes, first, second, images, pair_valid=None,
                    train: bool = False):
        """OP2L on the given ordered pairs (first[p], second[p]) of the D boxes (B, D, 4):
        pools the boxes and the pairs' union boxes and runs :meth:`relation_logits`
        -> (B, P, 3). first / second: static (P,) int arrays; pair_valid (B, P), train: as
        :meth:`relation_outputs`."""
        rel = self.cfg.relation
        pooled = self.pool_pairs(features, boxes)
        union = box_ops.union_box(boxes[:, first], boxes[:, second], xp=jnp)
        pooled_u = self.pool_pairs(features, union)
        masks = pixels = None
        if rel.region_stats or rel.box_masks:
            masks = pair_cues.union_masks(boxes[:, first], boxes[:, second], union,
                                          pooled_u.shape[1])
        if rel.pixel_size:
            pixels = pair_cues.union_pixels(images, boxes[:, first], boxes[:, second], union,
                                            int(rel.pixel_size), self.cfg.backbone.style)
        return self.relation_logits(pooled, pooled_u, first, second, masks, pixels,
                                    pair_valid, train)

    def relation_logits(self, pooled_objects, pooled_unions, first, second, union_masks=None,
                        pair_pixels=None, pair_valid=None, train: bool = False):
        """The relation head's composition on pooled features (the one definition; the ONNX
        exporter's verification calls it too).

        pooled_objects (B*D, g, g, C4) image-major; pooled_unions (B*P, g, g, C4) of the union
        boxes of the P pairs (first[p], second[p]) of each image, first / second (P,) int
        indices into the D slots; union_masks (B*P, g, g, 2) (``pair_cues.union_masks``, with
        box masks or region statistics); pair_pixels (B*P, s, s, 5)
        (``pair_cues.union_pixels``, with the pixel branch) -> logits (B, P, 3). pair_valid
        (B, P) and train: the relation MLP's BatchNorm in training (``RelationHead``).

        The union vector is the union branch's (with the masks as extra channels under
        ``relation.box_masks``), then the region statistics' and the pixel branch's vectors.
        """
        p = first.shape[0]
        b = pooled_unions.shape[0] // p
        d = pooled_objects.shape[0] // b
        rel = self.cfg.relation
        f1 = self.roi_vectors("rel_o1", pooled_objects).reshape(b, d, -1)
        f2 = self.roi_vectors("rel_o2", pooled_objects).reshape(b, d, -1)
        region = None
        if rel.region_stats:
            region = self.rel_region(pooled_unions, union_masks).reshape(b, p, -1)
        if rel.box_masks:
            pooled_unions = jnp.concatenate(
                [pooled_unions, union_masks.astype(pooled_unions.dtype)], axis=-1)
        fu = self.roi_vectors("rel_union", pooled_unions).reshape(b, p, -1)
        if region is not None:
            fu = jnp.concatenate([fu, region], axis=-1)
        if pair_pixels is not None:
            fu = jnp.concatenate([fu, self.rel_pixels(pair_pixels).reshape(b, p, -1)], axis=-1)
        return self.relation_head(f1[:, first], f2[:, second], fu, pair_valid, train)

    def dedup_outputs(self, features, boxes, classes, scores, valid):
        """``model.dedup`` on the first K detections (``perception/dedup.py``).

        boxes (B, N, 4) canvas pixels, classes, scores, valid (B, N), by score ->
        logits (B, K, K) of "j duplicates i" and pair_valid (B, K, K) (i < j, both valid with
        score > ``dedup.score_threshold``). The C4 features reach the head without gradient:
        its loss does not train the backbone.
        """
        dd = self.cfg.dedup
        k = min(int(dd.max_detections), boxes.shape[1])
        b = boxes.shape[0]
        kb = jax.lax.stop_gradient(boxes[:, :k])
        ks = jax.lax.stop_gradient(scores[:, :k])
        kv = valid[:, :k] & (ks > dd.score_threshold)
        pooled = self.pool(jax.lax.stop_gradient(features), kb)
        geo = dedup.pair_geometry(kb, ks, classes[:, :k], self.num_classes)
        logits = self.dedup_head(pooled.reshape((b, k) + pooled.shape[1:]), geo)
        return logits, dedup.candidate_pairs(kv)

    # ------------------------------------------------------------------ detections
    def detections(self, rois, roi_valid, cls_logits, box_deltas, image_size, max_output,
                   score_threshold):
        """Class-wise NMS of the RoIs' class-specific boxes (canvas pixels): boxes (B, D, 4),
        classes, scores, valid (B, D), by score, and keep_idx (B, D), the RoI of each."""
        probs = jax.nn.softmax(cls_logits, axis=-1)
        boxes = detection.class_boxes(rois, box_deltas, image_size, self.cfg.roi.box_stds,
                                      plus_one=self.plus_one)
        return detection.nms_detections(boxes, probs, roi_valid, self.cfg.test.nms_iou,
                                        max_output, score_threshold, plus_one=self.plus_one)

    def test_detections(self, feats, props, prop_valid, image_size, max_output,
                        score_threshold):
        """The object head on the proposals (B, R, 4), then class-wise NMS.

        With ``test.refine_boxes`` (not in the paper; iterative box regression as in Cascade
        R-CNN's ablations) a second pass: each RoI moves to its box of its best foreground
        class (decoded, clipped), is pooled and classified again, the two passes' class
        probabilities are averaged, and the boxes are the second pass's.
        Returns boxes (B, D, 4), classes, scores, valid, keep_idx (B, D) (``detections``),
        and the rois (B, R, 4) and pooled features (B, R, g, g, C4) the detections came from.
        """
        c = self.cfg

        def one_pass(rois):
            pooled, logits, deltas = self.object_outputs(feats, rois)
            boxes = detection.class_boxes(rois, deltas, image_size, c.roi.box_stds,
                                          plus_one=self.plus_one)
            return jax.nn.softmax(logits, axis=-1), boxes, pooled

        probs, boxes, pooled = one_pass(props)
        if c.test.refine_boxes:
            best = jnp.argmax(probs[..., 1:], axis=-1) + 1
            props = jnp.take_along_axis(boxes, best[..., None, None], axis=2)[:, :, 0]
            probs2, boxes, pooled = one_pass(props)
            probs = 0.5 * (probs + probs2)
        det = detection.nms_detections(boxes, probs, prop_valid, c.test.nms_iou, max_output,
                                       score_threshold, plus_one=self.plus_one)
        return (*det, props, pooled)

    # ------------------------------------------------------------------ inference
    def predict(self, images, image_size):
        """Inference on a fixed canvas.

        images (B, Hc, Wc, 3) RGB 0..255; image_size (B, 2) int32 valid (h, w) in the canvas.
        Returns a dict (canvas pixels):
          boxes (B, N, 4), classes (B, N) int32, scores (B, N), valid (B, N) bool: up to
            N = test.max_detections detections after class-wise NMS, by score (with
            ``model.dedup`` the first ``dedup.max_detections`` rescored, ``dedup.rescore``,
            and all re-sorted);
          grasps (B, N, T, 5), grasp_scores (B, N, T): each detection's top-T (grasp.top_n)
            candidates from its RoI, by graspable probability;
          relations (B, D, D, 3): probabilities for ordered pairs of the first D =
            relation.max_objects detections with score > relation.score_threshold (both
            directions averaged, ``labels.combine_directions``); relation_valid (B, D, D).
        """
        c = self.cfg
        b = images.shape[0]
        feats = self.extract(images)
        rpn_logits, rpn_deltas = self.rpn(feats)
        props, prop_valid = self.propose(rpn_logits, rpn_deltas, image_size,
                                         c.rpn.pre_nms_test, c.rpn.post_nms_test)
        boxes, classes, scores, valid, idx, props, pooled = self.test_detections(
            feats, props, prop_valid, image_size, c.test.max_detections,
            c.test.score_threshold)

        bi = jnp.arange(b)[:, None]
        if c.dedup.enabled:
            logits, pair_valid = self.dedup_outputs(feats, boxes, classes, scores, valid)
            scores, order = dedup.rescore(scores, valid, jax.nn.sigmoid(logits), pair_valid)
            boxes, classes, scores, valid, idx = (
                boxes[bi, order], classes[bi, order], scores[bi, order], valid[bi, order],
                idx[bi, order])
        g_deltas, g_logits = self.grasp_outputs(pooled[bi, idx])
        grasps, grasp_scores = grasp.top_grasps(
            g_deltas, g_logits, props[bi, idx], grid=c.roi.pool_size, k=c.grasp.k,
            anchor_size=c.grasp.anchor_size, std=c.grasp.std, top_n=c.grasp.top_n,
            decode=c.grasp.decode)

        d = c.relation.max_objects
        rel_valid_obj = valid[:, :d] & (scores[:, :d] > c.relation.score_threshold)
        if c.test.relation_directions == "class_major":
            logits, pair_valid = self.relation_outputs(feats, boxes[:, :d], rel_valid_obj, images)
            probs = class_major_directions(
                pairs_to_matrix(jax.nn.softmax(logits, -1), d), classes[:, :d], scores[:, :d])
        else:
            probs, pair_valid = self._relation_probs(feats, images, boxes[:, :d], rel_valid_obj)
        return dict(boxes=boxes, classes=classes, scores=scores, valid=valid,
                    grasps=grasps, grasp_scores=grasp_scores, relations=probs,
                    relation_valid=pairs_to_matrix(pair_valid, d, fill=False))

    def relations_on_boxes(self, images, image_size, boxes, valid):
        """The relation head on given boxes, as ``predict`` runs it on its detections: images
        (B, Hc, Wc, 3) RGB 0..255, image_size (B, 2) valid (h, w) (unused: the boxes are
        given), boxes (B, D, 4) canvas pixels, valid (B, D) -> (B, D, D, 3) probabilities,
        both directions averaged."""
        return self._relation_probs(self.extract(images), images, boxes, valid)[0]

    def _relation_probs(self, feats, images, boxes, valid):
        """Relation probabilities (B, D, D, 3) of boxes (B, D, 4), averaged over both
        directions (``labels.combine_directions``), and pair_valid (B, D(D-1))."""
        logits, pair_valid = self.relation_outputs(feats, boxes, valid, images)
        d = boxes.shape[1]
        probs = pairs_to_matrix(jax.nn.softmax(logits, -1), d)
        return combine_directions(probs, xp=jnp), pair_valid

    # ------------------------------------------------------------------ training
    def train_outputs(self, batch, key, online_relations: bool = False):
        """The training forward: predictions and their targets (dict of arrays).

        batch: the fixed-shape batch of ``data/record.py``. key: a PRNG key for the samplers.
        online_relations (static): also build relation pairs from this step's own detections.
        """
        c = self.cfg
        k_rpn, k_roi = jax.random.split(key)
        feats = self.extract(batch["image"])
        rpn_logits, rpn_deltas = self.rpn(feats)
        rpn_t = rpn.rpn_targets(
            k_rpn, jnp.asarray(self.anchors()), batch["boxes"], batch["object_valid"],
            batch["image_size"], positive_iou=c.rpn.positive_iou,
            negative_iou=c.rpn.negative_iou, num_samples=c.rpn.batch_per_image,
            positive_fraction=c.rpn.fg_fraction, allowed_border=float(c.rpn.allowed_border),
            positive_top_k=int(c.rpn.positive_top_k), top_k_min_iou=c.rpn.top_k_min_iou,
            plus_one=self.plus_one)
        props, prop_valid = self.propose(rpn_logits, rpn_deltas, batch["image_size"],
                                         c.rpn.pre_nms_train, c.rpn.post_nms_train)
        roi_t = detection.roi_targets(
            k_roi, props, prop_valid, batch["boxes"], batch["classes"], batch["object_valid"],
            num_samples=c.roi.batch_per_image, fg_fraction=c.roi.fg_fraction,
            fg_iou=c.roi.fg_iou, bg_iou_hi=c.roi.bg_iou_hi, bg_iou_lo=c.roi.bg_iou_lo,
            stds=tuple(c.roi.box_stds), plus_one=self.plus_one)
        rois = roi_t["rois"]
        pooled, cls_logits, box_deltas = self.object_outputs(feats, rois)

        # Foreground RoIs come first in the sample: the grasp head sees a static F of them.
        nf = int(round(c.roi.batch_per_image * c.roi.fg_fraction))
        grasp_t = grasp.grasp_targets(
            rois[:, :nf], roi_t["matched_gt"][:, :nf], roi_t["is_fg"][:, :nf],
            batch["grasps"], batch["grasp_owner"], batch["grasp_valid"],
            grid=c.roi.pool_size, k=c.grasp.k, anchor_size=c.grasp.anchor_size,
            std=c.grasp.std)
        g_deltas, g_logits = self.grasp_outputs(pooled[:, :nf])

        d = c.relation.max_objects
        rel_labels, _ = relation.relation_targets(batch["relations"][:, :d, :d],
                                                  batch["object_valid"][:, :d])
        pi, pj = ordered_pairs(d)
        gt_boxes, gt_valid = batch["boxes"][:, :d], batch["object_valid"][:, :d]
        if online_relations:
            det_boxes, det_classes, _, det_valid, _ = self.detections(
                rois, roi_t["roi_valid"], cls_logits, box_deltas, batch["image_size"],
                max_output=d, score_threshold=c.relation.score_threshold)
            det_boxes = jax.lax.stop_gradient(det_boxes)
            labels, valid = relation.relation_targets_for_detections(
                det_boxes, det_classes, det_valid, batch["boxes"], batch["classes"],
                batch["object_valid"], batch["relations"])
        if online_relations and c.relation.mlp_norm == "batch_norm":
            # One batch of both pair sets, as the authors' code has it: the relation MLP's
            # BatchNorm normalises with the valid pairs of both and moves its running
            # statistics once per step.
            (rel_logits, logits2), (rel_valid, valid2) = self._relation_outputs_joint(
                feats, (gt_boxes, det_boxes), (gt_valid, det_valid), batch["image"])
        else:
            rel_logits, rel_valid = self.relation_outputs(feats, gt_boxes, gt_valid,
                                                          batch["image"], train=True)
            if online_relations:
                # Without statistics in the head, one call per pair set computes the same.
                logits2, valid2 = self.relation_outputs(feats, det_boxes, det_valid,
                                                        batch["image"], train=True)
        out = dict(
            rpn_logits=rpn_logits, rpn_deltas=rpn_deltas, rpn_targets=rpn_t,
            cls_logits=cls_logits, box_deltas=box_deltas, roi_targets=roi_t,
            grasp_deltas=g_deltas, grasp_logits=g_logits, grasp_targets=grasp_t,
            grasp_roi_fg=roi_t["is_fg"][:, :nf] & roi_t["roi_valid"][:, :nf],
            rel_logits=rel_logits, rel_labels=rel_labels[:, pi, pj], rel_valid=rel_valid,
            num_proposals=jnp.sum(prop_valid, axis=1),
        )
        if online_relations:
            out["rel_logits_online"] = logits2
            out["rel_labels_online"] = labels[:, pi, pj]
            out["rel_valid_online"] = valid2 & valid[:, pi, pj]
        # The duplicate head trains in the online phase; it runs at init to create its weights.
        if c.dedup.enabled and (online_relations or self.is_initializing()):
            out.update(self._dedup_train_outputs(feats, props, prop_valid, batch))
        return out

    def _relation_outputs_joint(self, features, boxes, valid, images):
        """:meth:`relation_outputs` (train) on two sets of D boxes of each image in one batch.

        features (B, h, w, C4), images (B, Hc, Wc, 3); boxes: a pair of (B, D, 4), valid: a
        pair of (B, D) -> ((logits_a, logits_b), (pair_valid_a, pair_valid_b)), each (B, P, 3)
        / (B, P). The sets are interleaved per image ((2B, ...), image i's sets at rows 2i and
        2i + 1), so that under data parallelism each device keeps its own images' rows.
        """
        both = lambda a, b: jnp.stack([a, b], axis=1).reshape((-1,) + a.shape[1:])
        logits, pair_valid = self.relation_outputs(
            jnp.repeat(features, 2, axis=0), both(*boxes), both(*valid),
            jnp.repeat(images, 2, axis=0), train=True)
        split = lambda x: tuple(jnp.moveaxis(x.reshape((-1, 2) + x.shape[1:]), 1, 0))
        return split(logits), split(pair_valid)

    def _dedup_train_outputs(self, feats, props, prop_valid, batch):
        """``model.dedup`` on this step's test-time detections: the first
        ``rpn.post_nms_test`` proposals through the object head (and ``test.refine_boxes``),
        class-wise NMS, all without gradient; labels from ``dedup.duplicate_targets``."""
        dd = self.cfg.dedup
        n = min(int(self.cfg.rpn.post_nms_test), props.shape[1])
        f = jax.lax.stop_gradient(feats)
        boxes, classes, scores, valid, _, _, _ = self.test_detections(
            f, props[:, :n], prop_valid[:, :n], batch["image_size"], int(dd.max_detections),
            float(dd.score_threshold))
        boxes, scores = jax.lax.stop_gradient(boxes), jax.lax.stop_gradient(scores)
        logits, pair_valid = self.dedup_outputs(f, boxes, classes, scores, valid)
        k = logits.shape[1]
        labels, _ = dedup.duplicate_targets(
            boxes[:, :k], classes[:, :k], valid[:, :k] & (scores[:, :k] > dd.score_threshold),
            batch["boxes"], batch["classes"], batch["object_valid"],
            match_iou=dd.match_iou, label_iou=dd.label_iou)
        return dict(dedup_logits=logits, dedup_labels=labels, dedup_valid=pair_valid)
