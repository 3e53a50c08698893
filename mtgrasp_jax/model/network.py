"""The multi-task network: shared C4 features, RPN, object / grasp / relationship heads.

One Flax Linen module, ``MultiTaskNet``, with two entry points that are pure functions of
(variables, inputs):

* ``train_outputs(batch, key, online_relations)``: the training forward. It computes proposals,
  samples RoIs against the ground truth (``targets.py``, inside the same trace: static shapes),
  runs every head and returns predictions next to their targets; ``training/step.py`` turns
  them into losses.
* ``predict(images, image_size)``: the inference forward on a fixed canvas: padded detections,
  each with its top-N grasps, and relation probabilities for ordered pairs of the confident
  detections.

All coordinates are CANVAS pixels, x1y1x2y2 boxes and (cx, cy, w, h, theta) grasps
(``geometry/``). Images are (B, Hc, Wc, 3) float32 RGB in [0, 255]; the backbone's
normalisation (``model/resnet.normalise_image``) happens here.

Variable collections: ``params`` (trainable, but the frozen stages are masked in the optimizer)
and ``frozen`` (FrozenBatchNorm statistics, never trained).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mtgrasp_jax import targets as tgt
from mtgrasp_jax.geometry import boxes as box_ops
from mtgrasp_jax.geometry import grasps as grasp_ops
from mtgrasp_jax.labels import combine_directions
from mtgrasp_jax.model import tta
from mtgrasp_jax.model.dedup import DuplicateHead, candidate_pairs, pair_geometry, rescore
from mtgrasp_jax.model.heads import (
    GraspHead,
    ObjectHead,
    ObjectMaskHead,
    PairPixelBranch,
    RegionStatsBranch,
    RelationHead,
    RoIMLP,
    RoIPixelBranch,
    RPNHead,
    SemanticHead,
    mask_pair_features,
)
from mtgrasp_jax.model.resnet import (
    ResNetC4,
    ResNetConv5Head,
    arch_spec,
    feature_size,
    layer_strides,
    normalise_image,
    out_channels,
)
from mtgrasp_jax.ops.anchors import grasp_anchors, rpn_anchors
from mtgrasp_jax.ops.box_grid import resample_box_grid
from mtgrasp_jax.ops.nms import class_wise_nms, nms
from mtgrasp_jax.ops.roi_align import roi_align_gather, roi_align_per_image

FEATURE_STRIDE = 16  # the paper's; ``model.backbone.feature_stride`` may make it 8


def feature_stride(backbone_cfg) -> int:
    """Input pixels per C4 cell of a ``model.backbone`` config section: 16 or 8."""
    stride = int(backbone_cfg.get("feature_stride", FEATURE_STRIDE))
    layer_strides(stride)  # validates
    return stride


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


ROI_HEADS = ("conv5", "mlp")


def roi_head_kind(section) -> str:
    """``roi.head`` / ``relation.head`` of a config section: "conv5" (the paper's C4 head: a
    copy of ResNet layer4, then the spatial mean) or "mlp" (``heads.RoIMLP``)."""
    kind = section.get("head", "conv5")
    if kind not in ROI_HEADS:
        raise ValueError(f"head must be one of {ROI_HEADS}, got {kind!r}")
    return kind


def mask_config(model_cfg):
    """The ``model.mask`` section when the object mask head is on, else None."""
    mk = model_cfg.get("mask", None)
    return mk if mk is not None and mk.get("enabled", False) else None


def semantic_config(model_cfg):
    """The ``model.semantic`` section when the semantic head is on, else None (also for
    configs saved before the option existed)."""
    sm = model_cfg.get("semantic", None)
    return sm if sm is not None and sm.get("enabled", False) else None


SEMANTIC_STRIDE = 8  # input pixels per cell of the semantic head's map (layer2's stride)


def feature_channels(model_cfg, num_classes: int) -> int:
    """The channels of the feature map the heads see: C4, plus the semantic head's class
    probabilities (num_classes, background included) with ``model.semantic.feed``."""
    c4 = backbone_channels(model_cfg.backbone)[0]
    sm = semantic_config(model_cfg)
    return c4 + (num_classes if sm is not None and sm.get("feed", True) else 0)


def dedup_config(model_cfg):
    """The ``model.dedup`` section when the learned duplicate suppression is on, else None
    (also for configs saved before the option existed)."""
    d = model_cfg.get("dedup", None)
    return d if d is not None and d.get("enabled", False) else None


CLS_LOSSES = ("softmax", "sigmoid")


def sigmoid_classes(model_cfg) -> bool:
    """Whether the object head scores each class one-vs-rest (``roi.cls_loss = "sigmoid"``)
    rather than with one softmax over the classes and background (the paper; also for configs
    saved before the option existed)."""
    kind = model_cfg.roi.get("cls_loss", "softmax")
    if kind not in CLS_LOSSES:
        raise ValueError(f"roi.cls_loss must be one of {CLS_LOSSES}, got {kind!r}")
    return kind == "sigmoid"


def class_probabilities(cls_logits, model_cfg):
    """Object-head logits (..., C) -> class probabilities (..., C), column 0 background.

    softmax: the paper's. sigmoid: each foreground class's own probability (they need not sum
    to 1: two objects that share a box can both score high); column 0 is then 1 - the largest
    of them, so that argmax and "best foreground class" read as with the softmax."""
    if not sigmoid_classes(model_cfg):
        return jax.nn.softmax(cls_logits, axis=-1)
    fg = jax.nn.sigmoid(cls_logits[..., 1:])
    return jnp.concatenate([1.0 - jnp.max(fg, axis=-1, keepdims=True), fg], axis=-1)


STEM_STRIDE = 4  # input pixels per cell of the backbone stem's output
PIXEL_SOURCES = ("image", "stem")


def pixel_source(model_cfg) -> str:
    """``relation.pixel_source`` of a ``model`` config: what the relation pixel branch pools,
    "image" (the RGB pixels, the default) or "stem" (the backbone stem's features)."""
    src = model_cfg.relation.get("pixel_source", "image")
    if src not in PIXEL_SOURCES:
        raise ValueError(f"relation.pixel_source must be one of {PIXEL_SOURCES}, got {src!r}")
    return src


def uses_stem_pixels(model_cfg) -> bool:
    """Whether the relation pixel branch is on and pools the stem's features."""
    return bool(model_cfg.relation.get("pixel_size", 0)) and pixel_source(model_cfg) == "stem"


def backbone_channels(backbone_cfg) -> tuple[int, int]:
    """(C4, C5) of a ``model.backbone`` config, as the network builds them (``base_width``
    counts only with custom ``stage_sizes``)."""
    width = backbone_cfg.base_width if backbone_cfg.get("stage_sizes") else None
    return out_channels(backbone_cfg.depth, width)


def stem_channels(backbone_cfg) -> int:
    """The channels of the backbone stem's output (its width) for a ``model.backbone`` config."""
    sizes = tuple(backbone_cfg.stage_sizes) if backbone_cfg.get("stage_sizes") else None
    width = backbone_cfg.base_width if sizes else None
    return arch_spec(backbone_cfg.depth, sizes, width)[2]


class MultiTaskNet(nn.Module):
    """cfg: the ``model`` part of a config (a FrozenConfigDict); num_classes includes background;
    canvas: static (Hc, Wc)."""

    cfg: object
    num_classes: int
    canvas: tuple[int, int]

    def setup(self):
        c = self.cfg
        bb = c.backbone
        dtype = jnp.dtype(c.dtype)
        kw = dict(depth=bb.depth, style=bb.style, dtype=dtype, norm=bb.norm)
        if bb.get("stage_sizes"):
            kw.update(stage_sizes=tuple(bb.stage_sizes), base_width=bb.base_width)
        self.backbone = ResNetC4(frozen_stages=tuple(bb.frozen_stages),
                                 feature_stride=feature_stride(bb), **kw)
        head_kw = dict(kw)
        head_kw.pop("stage_sizes", None)
        if bb.get("stage_sizes"):
            head_kw["num_blocks"] = bb.conv5_blocks
        roi_head = roi_head_kind(c.roi)
        rel_head = roi_head_kind(c.relation)
        if c.roi.get("context_scale", 0.0) and roi_head != "mlp":
            raise ValueError("roi.context_scale > 0 needs roi.head = 'mlp' (the conv5 head "
                             f"takes C4 channels), got roi.head = {roi_head!r}")
        if c.roi.get("pixel_size", 0):
            if roi_head != "mlp":
                raise ValueError("roi.pixel_size > 0 needs roi.head = 'mlp' (the conv5 head "
                                 f"takes C4 channels), got roi.head = {roi_head!r}")
            widths = tuple(c.roi.pixel_widths)
            want = c.roi.pool_size * 2 ** (len(widths) - 1)
            if not widths or c.roi.pixel_size != want:
                raise ValueError(
                    f"roi.pixel_size must be roi.pool_size * 2^(len(roi.pixel_widths) - 1) "
                    f"= {want} (one stride-2 conv per width after the first), got "
                    f"roi.pixel_size = {c.roi.pixel_size}, roi.pixel_widths = {widths}")
            self.obj_pixels = RoIPixelBranch(widths=widths)
        if roi_head == "conv5":
            self.obj_conv5 = ResNetConv5Head(**head_kw)
        else:
            self.obj_mlp = RoIMLP(dims=tuple(c.roi.mlp_dims))
        if rel_head == "conv5":
            self.rel_conv5_o1 = ResNetConv5Head(**head_kw)
            self.rel_conv5_o2 = ResNetConv5Head(**head_kw)
            self.rel_conv5_union = ResNetConv5Head(**head_kw)
        else:
            dims = tuple(c.relation.mlp_dims)
            self.rel_mlp_o1 = RoIMLP(dims=dims)
            self.rel_mlp_o2 = RoIMLP(dims=dims)
            self.rel_mlp_union = RoIMLP(dims=dims)
        gated = bool(c.relation.get("gated_regions", False))
        if c.relation.get("pixel_size", 0):
            self.rel_pixels = PairPixelBranch(widths=tuple(c.relation.pixel_widths),
                                              embed=c.relation.pixel_embed,
                                              dims=tuple(c.relation.pixel_dims),
                                              gated=gated)
        if c.relation.get("region_stats", False):
            self.rel_region = RegionStatsBranch(embed=c.relation.region_embed,
                                                dims=tuple(c.relation.region_dims),
                                                gated=gated)
        if c.relation.get("box_masks", False) and rel_head == "conv5":
            # 1x1 conv, zero-initialised: the net starts as the plain OP2L union branch.
            self.rel_mask_proj = nn.Conv(feature_channels(c, self.num_classes), (1, 1),
                                         kernel_init=nn.initializers.zeros)
        if mask_config(c) is not None:
            self.rel_masks = ObjectMaskHead(widths=tuple(c.mask.widths))
            self.rel_mask_fc = nn.Dense(32, name="rel_mask_fc")
        sm = semantic_config(c)
        if sm is not None:
            self.semantic_head = SemanticHead(num_classes=self.num_classes,
                                              widths=tuple(sm.widths))
        self.rpn = RPNHead(num_anchors=len(c.rpn.scales) * len(c.rpn.ratios),
                           hidden=c.rpn.hidden, dtype=dtype)
        self.object_head = ObjectHead(
            self.num_classes,
            sigmoid_prior=float(c.roi.get("sigmoid_prior", 0.05)) if sigmoid_classes(c) else None)
        self.grasp_head = GraspHead(k=c.grasp.k, width=c.grasp.head_width, dtype=dtype)
        self.relation_head = RelationHead(hidden=tuple(c.relation.hidden))
        dd = dedup_config(c)
        if dd is not None:
            self.dedup_head = DuplicateHead(obj_dim=dd.obj_dim, dims=tuple(dd.dims))

    # ------------------------------------------------------------------ shared pieces
    def anchors(self) -> np.ndarray:
        """(h*w*A, 4) RPN anchors of the canvas (a NumPy constant)."""
        stride = feature_stride(self.cfg.backbone)
        h, w = (feature_size(n, feature_stride=stride) for n in self.canvas)
        r = self.cfg.rpn
        return rpn_anchors(h, w, stride=stride, base_size=r.base_size,
                           scales=tuple(r.scales), ratios=tuple(r.ratios))

    def extract(self, images, return_stem: bool = False, return_semantic: bool = False):
        """(B, Hc, Wc, 3) RGB 0..255 -> (B, Hc/s, Wc/s, F) features, s = ``feature_stride``,
        F = ``feature_channels``; with ``return_stem`` also the stem's output (``ResNetC4``),
        with ``return_semantic`` (``model.semantic`` only) also the semantic logits
        (B, Hc/8, Wc/8, num_classes): a tuple (features[, stem][, logits]) when either is set.

        With ``model.semantic`` (and its ``feed``, the default) the features are C4 with the
        semantic head's class probabilities appended as num_classes channels: their mean
        over each stride-s cell, no gradient (the head trains on its own loss only).
        """
        x = normalise_image(images, self.cfg.backbone.style, xp=jnp)
        sm = semantic_config(self.cfg)
        if return_semantic and sm is None:
            raise ValueError("return_semantic needs model.semantic.enabled = True")
        out = self.backbone(x.astype(jnp.dtype(self.cfg.dtype)), return_stem=return_stem,
                            return_c3=sm is not None)
        if sm is None:
            return out
        feats, *rest = out
        c3 = rest.pop()
        logits = self.semantic_head(c3, feats)
        if sm.get("feed", True):
            f = logits.shape[1] // feats.shape[1]
            probs = jax.lax.stop_gradient(jax.nn.softmax(logits, axis=-1))
            b, h, w, k = probs.shape
            probs = probs.reshape(b, h // f, f, w // f, f, k).mean(axis=(2, 4))
            feats = jnp.concatenate([feats, probs.astype(feats.dtype)], axis=-1)
        res = (feats, *rest) + ((logits,) if return_semantic else ())
        return res[0] if len(res) == 1 else res

    def extract_with_pixels(self, images, return_semantic: bool = False):
        """``extract`` and the relation pixel branch's input: (features, pixels[, semantic
        logits]).

        pixels is ``images`` itself (``relation.pixel_source = "image"``, the default, or no
        pixel branch) or the backbone stem's output (B, Hc/4, Wc/4, stem width) (``"stem"``).
        """
        if uses_stem_pixels(self.cfg):
            return self.extract(images, return_stem=True, return_semantic=return_semantic)
        if return_semantic:
            feats, logits = self.extract(images, return_semantic=True)
            return feats, images, logits
        return self.extract(images), images

    def pool(self, features, boxes):
        """RoIAlign ``boxes`` (B, N, 4) canvas pixels from features (B, h, w, C) ->
        (B * N, g, g, C), image-major."""
        b, n = boxes.shape[:2]
        r = self.cfg.roi
        pooled = roi_align_per_image(features, boxes, output_size=r.pool_size,
                                     spatial_scale=1.0 / feature_stride(self.cfg.backbone),
                                     sampling_ratio=r.sampling_ratio, aligned=r.aligned)
        return pooled.reshape((b * n,) + pooled.shape[2:])

    def propose(self, rpn_logits, rpn_deltas, image_size, pre_nms, post_nms):
        """Proposals per image (no gradient): (B, post_nms, 4) boxes and (B, post_nms) valid."""
        anchors = jnp.asarray(self.anchors())
        r = self.cfg.rpn
        boxes = box_ops.decode(jax.lax.stop_gradient(rpn_deltas), anchors, xp=jnp)
        hw = image_size.astype(jnp.float32)
        boxes = box_ops.clip_to_image(boxes, hw[:, 0:1], hw[:, 1:2], xp=jnp)
        wh = boxes[..., 2:] - boxes[..., :2]
        valid = jnp.all(wh >= r.min_size, axis=-1)
        scores = jax.lax.stop_gradient(rpn_logits)
        pre = min(pre_nms, anchors.shape[0])
        post = min(post_nms, pre)

        def one(b, s, v):
            idx, keep = nms(b, s, r.nms_iou, post, valid=v, pre_nms_top_k=pre)
            return b[idx], keep

        props, keep = jax.vmap(one)(boxes, scores, valid)
        return props, keep

    def object_outputs(self, features, rois, images=None):
        """rois (B, R, 4) -> pooled (B, R, g, g, C4), logits (B, R, C), deltas (B, R, C, 4).

        With ``roi.context_scale = k > 0`` (an "mlp" object head only) the head also sees the
        RoI's surroundings: the box scaled by k about its centre
        (``geometry.boxes.scale_about_centre``) is pooled too and concatenated on the channel
        axis, (R, g, g, 2 C4); ``pooled`` (for the grasp head) stays the box's.
        With ``roi.pixel_size = s > 0`` (an "mlp" head only) the RoI's pixels (``images``
        (B, Hc, Wc, 3) RGB 0..255, gathered at s x s, no gradient) go through
        ``heads.RoIPixelBranch`` and are concatenated the same way, (R, g, g, C4 + width).
        """
        b, n = rois.shape[:2]
        pooled = self.pool(features, rois)
        x = pooled
        k = self.cfg.roi.get("context_scale", 0.0)
        if k:
            context = self.pool(features, box_ops.scale_about_centre(rois, k, xp=jnp))
            x = jnp.concatenate([pooled, context], axis=-1)
        s = int(self.cfg.roi.get("pixel_size", 0))
        if s:
            if images is None:
                raise ValueError("roi.pixel_size > 0 needs the images in object_outputs")
            img = normalise_image(jax.lax.stop_gradient(images), self.cfg.backbone.style,
                                  xp=jnp)
            crops = roi_align_gather(img, jax.lax.stop_gradient(rois), output_size=s,
                                     spatial_scale=1.0, sampling_ratio=2, aligned=True)
            x = jnp.concatenate(
                [x, self.obj_pixels(crops.reshape((b * n, s, s, 3))).astype(x.dtype)], axis=-1)
        logits, deltas = self.object_head(self.roi_vectors("obj", x))
        return (pooled.reshape((b, n) + pooled.shape[1:]), logits.reshape(b, n, -1),
                deltas.reshape(b, n, self.num_classes, 4))

    def grasp_outputs(self, pooled):
        """pooled (B, F, g, g, C4) -> deltas (B, F, g*g*k, 5), logits (B, F, g*g*k, 2)."""
        b, f = pooled.shape[:2]
        deltas, logits = self.grasp_head(pooled.reshape((b * f,) + pooled.shape[2:]))
        return deltas.reshape(b, f, -1, 5), logits.reshape(b, f, -1, 2)

    def relation_outputs(self, features, boxes, valid, pixels=None, return_masks=False):
        """OP2L on every ordered pair of the D object slots.

        boxes (B, D, 4), valid (B, D) -> logits (B, D(D-1), 3) on ``ordered_pairs(D)``,
        pair_valid (B, D(D-1)). ``pixels`` (``extract_with_pixels``) are needed only with
        the pixel branch (``relation.pixel_size > 0``). With ``model.mask`` each slot's
        full and visible masks (``heads.ObjectMaskHead`` on its pooled C4 features) are moved
        onto the pair's union box (``mask.pair_grid`` cells a side; no gradient from the
        relation loss) and their ``heads.mask_pair_features`` join the union branch's vector;
        ``return_masks`` then also returns the mask logits (B, D, 2g, 2g, 2).
        """
        b, d = boxes.shape[:2]
        pi, pj = ordered_pairs(d)
        pooled = self.pool(features, boxes)
        f1 = self.roi_vectors("rel_o1", pooled).reshape(b, d, -1)
        f2 = self.roi_vectors("rel_o2", pooled).reshape(b, d, -1)
        union = box_ops.union_box(boxes[:, pi], boxes[:, pj], xp=jnp)
        pooled_u = self.pool(features, union)
        rel = self.cfg.relation
        region = None
        if rel.get("region_stats", False) or rel.get("box_masks", False):
            masks = self.union_masks(boxes[:, pi], boxes[:, pj], union, pooled_u.shape[1])
        if rel.get("region_stats", False):
            region = self.rel_region(pooled_u, masks).reshape(b, len(pi), -1)
        if rel.get("box_masks", False):
            pooled_u = self.union_input_with_masks(pooled_u, masks)
        fu = self.roi_vectors("rel_union", pooled_u).reshape(b, len(pi), -1)
        if region is not None:
            fu = jnp.concatenate([fu, region], axis=-1)
        if self.cfg.relation.get("pixel_size", 0):
            fp = self.pair_pixel_vectors(pixels, boxes[:, pi], boxes[:, pj], union)
            fu = jnp.concatenate([fu, fp], axis=-1)
        mask_logits = None
        if mask_config(self.cfg) is not None:
            mask_logits = self.object_masks(pooled.reshape((b, d) + pooled.shape[1:]), boxes,
                                            pixels)
            fu = jnp.concatenate([fu, self.mask_pair_vectors(mask_logits, boxes, union)],
                                 axis=-1)
        elif return_masks:
            raise ValueError("return_masks needs model.mask.enabled = True")
        logits = self.relation_head(f1[:, pi], f2[:, pj], fu)
        if return_masks:
            return logits, valid[:, pi] & valid[:, pj], mask_logits
        return logits, valid[:, pi] & valid[:, pj]

    def mask_pair_vectors(self, mask_logits, boxes, union):
        """``model.mask``: mask logits (B, D, S, S, 2) of the slots' boxes (B, D, 4),
        union boxes (B, P, 4) of ``ordered_pairs(D)`` -> (B, P, 32): ReLU(Dense) of
        ``heads.mask_pair_features`` of o1's and o2's masks on the union box's grid."""
        d = boxes.shape[1]
        pi, pj = ordered_pairs(d)
        probs = jax.lax.stop_gradient(jax.nn.sigmoid(mask_logits.astype(jnp.float32)))
        bx = jax.lax.stop_gradient(boxes.astype(jnp.float32))
        un = jax.lax.stop_gradient(union.astype(jnp.float32))
        g = int(self.cfg.mask.pair_grid)
        m1 = resample_box_grid(probs[:, pi], bx[:, pi], un, g)
        m2 = resample_box_grid(probs[:, pj], bx[:, pj], un, g)
        return nn.relu(self.rel_mask_fc(mask_pair_features(m1, m2)))

    def roi_vectors(self, branch: str, pooled):
        """Pooled RoIs (R, g, g, C4) -> feature vectors (R, F) of one branch ("obj", "rel_o1",
        "rel_o2", "rel_union"): its conv5 copy + spatial mean (the paper), or its ``RoIMLP``.
        (A union branch with ``relation.box_masks`` and an MLP gets C4 + 2 channels.)"""
        section = self.cfg.roi if branch == "obj" else self.cfg.relation
        kind = roi_head_kind(section)
        suffix = "" if branch == "obj" else branch[len("rel"):]
        prefix = "obj" if branch == "obj" else "rel"
        module = getattr(self, f"{prefix}_{kind}{suffix}")
        if kind == "conv5":
            return jnp.mean(module(pooled).astype(jnp.float32), axis=(1, 2))
        return module(pooled)

    def pair_pixel_vectors(self, pixels, boxes_1, boxes_2, union):
        """The pixel branch (``heads.PairPixelBranch``): pixels from ``extract_with_pixels``
        (the images (B, Hc, Wc, 3) RGB 0..255, or the stem's output (B, Hc/4, Wc/4, Cs));
        boxes_1, boxes_2, union (B, P, 4) canvas pixels -> (B, P, F).

        The union box of the normalised image (spatial scale 1) or of the stem's features
        (scale 1/4) is RoIAligned at s x s (s = ``relation.pixel_size``; sampling ratio 2,
        aligned) and the masks of o1 and o2 (``box_coverage_grid``) are appended as the last
        two channels.
        """
        if pixels is None:
            raise ValueError("relation.pixel_size > 0 needs the pixels in relation_outputs")
        s = int(self.cfg.relation.pixel_size)
        b, p = union.shape[:2]
        crops = self.pixel_crops(pixels, union, s)
        masks = jnp.stack([box_ops.box_coverage_grid(boxes_1, union, s, xp=jnp),
                           box_ops.box_coverage_grid(boxes_2, union, s, xp=jnp)], axis=-1)
        x = jnp.concatenate([crops, jax.lax.stop_gradient(masks)], axis=-1)
        return self.rel_pixels(x.reshape((b * p, s, s, x.shape[-1]))).reshape(b, p, -1)

    def pixel_crops(self, pixels, boxes, size):
        """Crops of ``extract_with_pixels``'s pixels: boxes (B, N, 4) canvas pixels ->
        (B, N, size, size, Cp), RoIAligned (sampling ratio 2, aligned) from the normalised
        image (spatial scale 1, no gradient) or from the stem's features (scale 1/4, which
        train through the crop)."""
        if pixel_source(self.cfg) == "stem":
            # The stem features train through this crop: the separable form differentiates
            # well on XLA:CPU.
            x, scale, crop = pixels.astype(jnp.float32), 1.0 / STEM_STRIDE, roi_align_per_image
        else:
            # No gradient to the image: gathering the samples' neighbours reads far fewer
            # values than contracting every row and column of the (Hc, Wc) image.
            x = normalise_image(jax.lax.stop_gradient(pixels), self.cfg.backbone.style, xp=jnp)
            scale, crop = 1.0, roi_align_gather
        return crop(x, jax.lax.stop_gradient(boxes), output_size=size, spatial_scale=scale,
                    sampling_ratio=2, aligned=True)

    def object_masks(self, pooled, boxes, pixels=None):
        """``model.mask``: pooled C4 features (B, N, g, g, C4) of boxes (B, N, 4) -> mask
        logits (B, N, 2g, 2g, 2) (``heads.ObjectMaskHead``); with ``mask.pixels`` the head
        also sees the boxes' pixels (:meth:`pixel_crops` at 2g x 2g)."""
        b, n = boxes.shape[:2]
        g = pooled.shape[2]
        crops = None
        if self.cfg.mask.get("pixels", False):
            if pixels is None:
                raise ValueError("model.mask.pixels needs the pixels (extract_with_pixels)")
            crops = self.pixel_crops(pixels, boxes, 2 * g)
            crops = crops.reshape((b * n,) + crops.shape[2:])
        logits = self.rel_masks(pooled.reshape((b * n,) + pooled.shape[2:]), crops)
        return logits.reshape((b, n) + logits.shape[1:])

    def add_box_masks(self, pooled_u, boxes_1, boxes_2, union):
        """Mark where o1 and o2 lie in their union RoI (``relation.box_masks``).

        pooled_u (B*P, g, g, C4); boxes_1, boxes_2, union (B, P, 4). The masks (B*P, g, g, 2)
        are each box's exact coverage of the RoIAlign bins (``box_coverage_grid``): channel 0
        is o1, channel 1 is o2, so the union branch sees which object is which (without them
        the union features of (i, j) and (j, i) are identical). An MLP union branch gets them
        as two extra channels; a conv5 one gets them through a zero-initialised 1x1 conv added
        to its input (so pretrained conv5 weights keep their shapes).
        """
        return self.union_input_with_masks(
            pooled_u, self.union_masks(boxes_1, boxes_2, union, pooled_u.shape[1]))

    def union_input_with_masks(self, pooled_u, masks):
        """pooled_u (B*P, g, g, C4) and ``union_masks`` (B*P, g, g, 2) -> the union branch's
        input: (.., C4) + ``rel_mask_proj(masks)`` (conv5) or (.., C4 + 2) concatenated (mlp)."""
        if roi_head_kind(self.cfg.relation) == "conv5":
            return pooled_u + self.rel_mask_proj(masks).astype(pooled_u.dtype)
        return jnp.concatenate([pooled_u, masks.astype(pooled_u.dtype)], axis=-1)

    @staticmethod
    def union_masks(boxes_1, boxes_2, union, g):
        """(B, P, 4) boxes of o1, o2 and their union -> (B*P, g, g, 2): each box's exact
        coverage of the union RoI's g x g bins (channel 0 o1, 1 o2), no gradient."""
        m = jnp.stack([box_ops.box_coverage_grid(boxes_1, union, g, xp=jnp),
                       box_ops.box_coverage_grid(boxes_2, union, g, xp=jnp)], axis=-1)
        return jax.lax.stop_gradient(m.reshape((-1, g, g, 2)))

    def dedup_outputs(self, features, boxes, classes, scores, valid):
        """``model.dedup`` on the first K detections (``model/dedup.py``).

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
        geo = pair_geometry(kb, ks, classes[:, :k], self.num_classes)
        logits = self.dedup_head(pooled.reshape((b, k) + pooled.shape[1:]), geo)
        return logits, candidate_pairs(kv)

    def grasp_rois(self, rois):
        """Oriented anchors of the RoIs (B, F, 4) -> (B, F, g*g*k, 5)."""
        g = self.cfg.grasp
        return grasp_anchors(rois, grid=self.cfg.roi.pool_size, k=g.k, size=g.anchor_size,
                             xp=jnp)

    # ------------------------------------------------------------------ training
    def train_outputs(self, batch, key, online_relations: bool = False):
        """The training forward: predictions and their targets (dict of arrays).

        batch: the fixed-shape batch of ``data/record.py``. key: a PRNG key for the samplers.
        online_relations (static): also build relation pairs from this step's own detections.
        """
        c = self.cfg
        k_rpn, k_roi = jax.random.split(key)
        semantic = semantic_config(c) is not None
        if semantic:
            feats, pixels, sem_logits = self.extract_with_pixels(batch["image"],
                                                                 return_semantic=True)
        else:
            feats, pixels = self.extract_with_pixels(batch["image"])
        rpn_logits, rpn_deltas = self.rpn(feats)
        anchors = jnp.asarray(self.anchors())
        rpn_t = tgt.rpn_targets(
            k_rpn, anchors, batch["boxes"], batch["object_valid"], batch["image_size"],
            positive_iou=c.rpn.positive_iou, negative_iou=c.rpn.negative_iou,
            num_samples=c.rpn.batch_per_image, positive_fraction=c.rpn.fg_fraction,
            allowed_border=float(c.rpn.get("allowed_border", 0.0)),
            positive_top_k=int(c.rpn.get("positive_top_k", 0)),
            top_k_min_iou=c.rpn.get("top_k_min_iou", None))
        props, prop_valid = self.propose(rpn_logits, rpn_deltas, batch["image_size"],
                                         c.rpn.pre_nms_train, c.rpn.post_nms_train)
        roi_t = tgt.roi_targets(
            k_roi, props, prop_valid, batch["boxes"], batch["classes"], batch["object_valid"],
            num_samples=c.roi.batch_per_image, fg_fraction=c.roi.fg_fraction,
            fg_iou=c.roi.fg_iou, bg_iou_hi=c.roi.bg_iou_hi, bg_iou_lo=c.roi.bg_iou_lo,
            stds=tuple(c.roi.box_stds),
            num_classes=self.num_classes if sigmoid_classes(c) else None,
            balance_fg=bool(c.roi.get("balance_fg", False)))
        rois = roi_t["rois"]
        pooled, cls_logits, box_deltas = self.object_outputs(feats, rois, batch["image"])

        # Foreground RoIs come first in the sample: the grasp head sees a static F of them
        # (all foreground slots, or the first grasp.max_rois).
        nf = int(round(c.roi.batch_per_image * c.roi.fg_fraction))
        if c.grasp.get("max_rois", 0):
            nf = min(nf, int(c.grasp.max_rois))
        grasp_t = tgt.grasp_targets(
            rois[:, :nf], roi_t["matched_gt"][:, :nf], roi_t["is_fg"][:, :nf],
            batch["grasps"], batch["grasp_owner"], batch["grasp_valid"],
            grid=c.roi.pool_size, k=c.grasp.k, anchor_size=c.grasp.anchor_size,
            std=c.grasp.std)
        g_deltas, g_logits = self.grasp_outputs(pooled[:, :nf])

        d = c.relation.max_objects
        rel_labels, _ = tgt.relation_targets(batch["relations"][:, :d, :d],
                                             batch["object_valid"][:, :d])
        pi, pj = ordered_pairs(d)
        mask_head = mask_config(c) is not None
        rel = self.relation_outputs(feats, batch["boxes"][:, :d], batch["object_valid"][:, :d],
                                    pixels, return_masks=mask_head)
        rel_logits, rel_valid = rel[:2]
        for option, on in (("model.mask.enabled", mask_head), ("model.semantic.enabled", semantic)):
            if on and "masks" not in batch:
                raise ValueError(f"{option} needs the scenes' object masks in the batch: set "
                                 "data.object_masks = True (the built-in synthetic scenes "
                                 "have them; VMRD has none)")
        out = dict(
            rpn_logits=rpn_logits, rpn_deltas=rpn_deltas, rpn_targets=rpn_t,
            cls_logits=cls_logits, box_deltas=box_deltas, roi_targets=roi_t,
            grasp_deltas=g_deltas, grasp_logits=g_logits, grasp_targets=grasp_t,
            grasp_roi_fg=roi_t["is_fg"][:, :nf] & roi_t["roi_valid"][:, :nf],
            rel_logits=rel_logits, rel_labels=rel_labels[:, pi, pj], rel_valid=rel_valid,
            num_proposals=jnp.sum(prop_valid, axis=1),
        )
        if mask_head:
            out.update(self._mask_train_outputs(rel[2], batch, rois, roi_t, pooled, pixels))
        if semantic:
            labels, cell_valid = tgt.semantic_targets(
                batch["masks"], batch["classes"], batch["object_valid"], batch["relations"],
                batch["image_size"], stride=SEMANTIC_STRIDE)
            out.update(semantic_logits=sem_logits, semantic_labels=labels,
                       semantic_valid=cell_valid)
        if online_relations:
            det_boxes, det_classes, _, det_valid, _ = self._detections(
                rois, roi_t["roi_valid"], cls_logits, box_deltas, batch["image_size"],
                max_output=d, score_threshold=c.relation.score_threshold)
            det_boxes = jax.lax.stop_gradient(det_boxes)
            labels, valid = tgt.relation_targets_for_detections(
                det_boxes, det_classes, det_valid, batch["boxes"], batch["classes"],
                batch["object_valid"], batch["relations"])
            logits2, valid2 = self.relation_outputs(feats, det_boxes, det_valid, pixels)
            out["rel_logits_online"] = logits2
            out["rel_labels_online"] = labels[:, pi, pj]
            out["rel_valid_online"] = valid2 & valid[:, pi, pj]
        # The duplicate head trains in the online phase; it runs at init to create its weights.
        if dedup_config(c) is not None and (online_relations or self.is_initializing()):
            out.update(self._dedup_train_outputs(feats, props, prop_valid, batch))
        return out

    def _mask_train_outputs(self, slot_logits, batch, rois, roi_t, pooled, pixels):
        """``model.mask``: the mask logits, targets and valid flags of the loss.

        The relation head's D GT slots always train the head (their logits come from
        ``relation_outputs``); with ``mask.train_rois = k > 0`` the first k foreground RoI
        slots of the object head (their pooled C4 features) do too, against the masks of the
        objects they matched. -> mask_logits (B, D + k, S, S, 2), mask_targets (same),
        mask_valid (B, D + k) bool (the loss reads only the valid ones; a background RoI's
        targets mean nothing).
        """
        d = slot_logits.shape[1]
        b = slot_logits.shape[0]
        owner = jnp.broadcast_to(jnp.arange(d, dtype=jnp.int32), (b, d))
        boxes = batch["boxes"][:, :d]
        logits = slot_logits
        valid = batch["object_valid"][:, :d]
        k = int(self.cfg.mask.get("train_rois", 0))
        if k:
            nf = int(round(self.cfg.roi.batch_per_image * self.cfg.roi.fg_fraction))
            k = min(k, nf)
            roi_logits = self.object_masks(pooled[:, :k], rois[:, :k], pixels)
            logits = jnp.concatenate([logits, roi_logits], axis=1)
            boxes = jnp.concatenate([boxes, rois[:, :k]], axis=1)
            owner = jnp.concatenate([owner, roi_t["matched_gt"][:, :k].astype(jnp.int32)], 1)
            valid = jnp.concatenate(
                [valid, roi_t["is_fg"][:, :k] & roi_t["roi_valid"][:, :k]], axis=1)
        targets = tgt.object_mask_targets(batch["masks"], boxes, owner, batch["object_valid"],
                                          batch["relations"], size=slot_logits.shape[2])
        return dict(mask_logits=logits, mask_targets=targets, mask_valid=valid)

    def _dedup_train_outputs(self, feats, props, prop_valid, batch):
        """``model.dedup`` on this step's test-time detections: the first
        ``rpn.post_nms_test`` proposals through the object head (and ``test.refine_boxes``),
        class-wise NMS, all without gradient; labels from ``targets.duplicate_targets``."""
        c = self.cfg
        dd = c.dedup
        n = min(int(c.rpn.post_nms_test), props.shape[1])
        f = jax.lax.stop_gradient(feats)
        boxes, classes, scores, valid, _, _, _ = self.test_detections(
            f, props[:, :n], prop_valid[:, :n], batch["image_size"], int(dd.max_detections),
            float(dd.score_threshold), batch["image"])
        boxes, scores = jax.lax.stop_gradient(boxes), jax.lax.stop_gradient(scores)
        logits, pair_valid = self.dedup_outputs(f, boxes, classes, scores, valid)
        k = logits.shape[1]
        labels, _ = tgt.duplicate_targets(
            boxes[:, :k], classes[:, :k], valid[:, :k] & (scores[:, :k] > dd.score_threshold),
            batch["boxes"], batch["classes"], batch["object_valid"],
            match_iou=dd.match_iou, label_iou=dd.label_iou)
        return dict(dedup_logits=logits, dedup_labels=labels, dedup_valid=pair_valid)

    # ------------------------------------------------------------------ inference
    def _class_boxes(self, rois, box_deltas, image_size):
        """rois (B, R, 4), deltas (B, R, C, 4) -> class-specific boxes (B, R, C, 4), decoded
        with ``roi.box_stds`` and clipped to each image's valid size."""
        boxes = box_ops.decode(box_deltas, rois[:, :, None, :], tuple(self.cfg.roi.box_stds),
                               xp=jnp)
        hw = image_size.astype(jnp.float32)[:, None, None, :]
        return box_ops.clip_to_image(boxes, hw[..., 0], hw[..., 1], xp=jnp)

    def _detections(self, rois, roi_valid, cls_logits, box_deltas, image_size, max_output,
                    score_threshold):
        """Class-wise NMS of the RoIs' class-specific boxes (canvas pixels).

        Returns boxes (B, D, 4), classes (B, D), scores (B, D), valid (B, D), sorted by score,
        and keep_idx (B, D): the RoI each detection came from.
        """
        probs = class_probabilities(cls_logits, self.cfg)
        boxes = self._class_boxes(rois, box_deltas, image_size)
        return self._nms_detections(boxes, probs, roi_valid, max_output, score_threshold)

    def _nms_detections(self, boxes, probs, roi_valid, max_output, score_threshold):
        """Class-wise NMS of class-specific boxes (B, R, C, 4) with class probabilities
        (B, R, C); returns what ``_detections`` returns."""
        c = self.cfg

        def one(b, s, v):
            idx, cls, score, keep = class_wise_nms(
                b, s, c.test.nms_iou, max_output, score_threshold, valid=v)
            return b[idx, cls], cls, score, keep, idx

        return jax.vmap(one)(boxes, probs, roi_valid)

    def test_detections(self, feats, props, prop_valid, image_size, max_output,
                        score_threshold, images=None):
        """The object head on the proposals (B, R, 4) (and its second pass with
        ``test.refine_boxes``), then class-wise NMS: ``_view_detections`` on one view.

        Returns boxes (B, D, 4), classes, scores, valid, keep_idx (B, D) (``_detections``),
        and the rois (B, R, 4) and pooled features (B, R, g, g, C4) the detections came from.
        """
        return self._view_detections([feats], [images], tta.views(1), props, prop_valid,
                                     image_size, max_output, score_threshold)

    def _view_pass(self, feats_v, images_v, vs, rois, image_size):
        """The object head on rois (B, R, 4) in every view (``model/tta.py``): class
        probabilities (B, R, C) and class boxes (B, R, C, 4, decoded and clipped in each view,
        mapped back) averaged over the views, and the first (identity) view's pooled
        features (B, R, g, g, C4)."""
        hw = image_size.astype(jnp.float32)
        h, w = hw[:, 0:1], hw[:, 1:2]
        probs = boxes = pooled0 = None
        for (fx, fy), f, im in zip(vs, feats_v, images_v, strict=True):
            r = box_ops.flip_boxes(rois, h, w, fx, fy, xp=jnp)
            pooled, logits, deltas = self.object_outputs(f, r, im)
            cb = box_ops.flip_boxes(self._class_boxes(r, deltas, image_size), h[..., None],
                                    w[..., None], fx, fy, xp=jnp)
            p = class_probabilities(logits, self.cfg)
            if pooled0 is None:
                probs, boxes, pooled0 = p, cb, pooled
            else:
                probs, boxes = probs + p, boxes + cb
        return probs / len(vs), boxes / len(vs), pooled0

    def _view_detections(self, feats_v, images_v, vs, props, prop_valid, image_size,
                         max_output, score_threshold):
        """The object head on the proposals (B, R, 4) over the test-time views
        (``_view_pass``), then class-wise NMS; the identity view's frame.

        With ``test.refine_boxes`` (not in the paper; iterative box regression as in Cascade
        R-CNN's ablations) a second pass: each RoI moves to its box of its best foreground
        class (decoded, clipped), is pooled and classified again, the two passes' class
        probabilities are averaged, and the boxes are the second pass's. Returns what
        ``test_detections`` returns.
        """
        probs, boxes, pooled = self._view_pass(feats_v, images_v, vs, props, image_size)
        if self.cfg.test.get("refine_boxes", False):
            best = jnp.argmax(probs[..., 1:], axis=-1) + 1
            props = jnp.take_along_axis(boxes, best[..., None, None], axis=2)[:, :, 0]
            probs2, boxes, pooled = self._view_pass(feats_v, images_v, vs, props, image_size)
            probs = 0.5 * (probs + probs2)
        det = self._nms_detections(boxes, probs, prop_valid, max_output, score_threshold)
        return (*det, props, pooled)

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
        vs, feats_v, pixels_v, images_v = self._views(images, image_size)
        feats = feats_v[0]
        rpn_logits, rpn_deltas = self.rpn(feats)
        props, prop_valid = self.propose(rpn_logits, rpn_deltas, image_size,
                                         c.rpn.pre_nms_test, c.rpn.post_nms_test)
        boxes, classes, scores, valid, idx, props, pooled = self._view_detections(
            feats_v, images_v, vs, props, prop_valid, image_size, c.test.max_detections,
            c.test.score_threshold)

        bi = jnp.arange(b)[:, None]
        if dedup_config(c) is not None:
            def dedup_probs(f, _, bx):
                logits, pv = self.dedup_outputs(f, bx, classes, scores, valid)
                return jax.nn.sigmoid(logits), pv

            dup, pair_valid = self._mean_over_views(dedup_probs, vs, feats_v, pixels_v, boxes,
                                                    image_size)
            scores, order = rescore(scores, valid, dup, pair_valid)
            boxes, classes, scores, valid, idx = (
                boxes[bi, order], classes[bi, order], scores[bi, order], valid[bi, order],
                idx[bi, order])
        det_rois = props[bi, idx]
        g_deltas, g_logits = self.grasp_outputs(pooled[bi, idx])
        g_boxes = grasp_ops.decode(g_deltas, self.grasp_rois(det_rois), c.grasp.k,
                                   c.grasp.std, xp=jnp)
        g_scores = jax.nn.softmax(g_logits, axis=-1)[..., 1]
        top_s, top_i = jax.lax.top_k(g_scores, c.grasp.top_n)
        grasps = jnp.take_along_axis(g_boxes, top_i[..., None], axis=2)

        d = c.relation.max_objects
        rel_valid_obj = valid[:, :d] & (scores[:, :d] > c.relation.score_threshold)
        probs, pair_valid = self._relation_probs(vs, feats_v, pixels_v, boxes[:, :d],
                                                 rel_valid_obj, image_size)
        return dict(boxes=boxes, classes=classes, scores=scores, valid=valid,
                    grasps=grasps, grasp_scores=top_s, relations=probs,
                    relation_valid=pairs_to_matrix(pair_valid, d, fill=False))

    def relations_on_boxes(self, images, image_size, boxes, valid):
        """The relation head on given boxes, as ``predict`` runs it on its detections (over the
        same test-time views): images (B, Hc, Wc, 3) RGB 0..255, image_size (B, 2) valid (h,
        w), boxes (B, D, 4) canvas pixels, valid (B, D) -> (B, D, D, 3) probabilities, both
        directions averaged."""
        vs, feats_v, pixels_v, _ = self._views(images, image_size)
        return self._relation_probs(vs, feats_v, pixels_v, boxes, valid, image_size)[0]

    # ------------------------------------------------------------------ test-time views
    def _views(self, images, image_size):
        """The backbone on each test-time view (``test.tta_views``, ``model/tta.py``) ->
        (views, features, pixels, images), one list entry per view, the identity first."""
        vs = tta.views(int(self.cfg.test.get("tta_views", 1)))
        if len(vs) == 1:
            feats, pixels = self.extract_with_pixels(images)
            return vs, [feats], [pixels], [images]
        b = images.shape[0]
        images_v = [tta.flip_within(images, image_size, fx, fy) for fx, fy in vs]
        feats_all, pixels_all = self.extract_with_pixels(jnp.concatenate(images_v, 0))
        feats_v = [feats_all[k * b:(k + 1) * b] for k in range(len(vs))]
        pixels_v = [pixels_all[k * b:(k + 1) * b] for k in range(len(vs))]
        return vs, feats_v, pixels_v, images_v

    @staticmethod
    def _mean_over_views(fn, vs, feats_v, pixels_v, boxes, image_size):
        """fn(features, pixels, boxes (B, N, 4) flipped into that view) -> (values, mask):
        the values averaged over the views, the (view-independent) mask."""
        hw = image_size.astype(jnp.float32)
        h, w = hw[:, 0:1], hw[:, 1:2]
        total = mask = None
        for (fx, fy), f, px in zip(vs, feats_v, pixels_v, strict=True):
            v, mask = fn(f, px, box_ops.flip_boxes(boxes, h, w, fx, fy, xp=jnp))
            total = v if total is None else total + v
        return (total if len(vs) == 1 else total / len(vs)), mask

    def _relation_probs(self, vs, feats_v, pixels_v, boxes, valid, image_size):
        """Relation probabilities (B, D, D, 3) of boxes (B, D, 4), averaged over the views and
        over both directions (``labels.combine_directions``), and pair_valid (B, D(D-1))."""
        def probs(f, px, bx):
            logits, pv = self.relation_outputs(f, bx, valid, px)
            return jax.nn.softmax(logits, -1), pv

        p, pair_valid = self._mean_over_views(probs, vs, feats_v, pixels_v, boxes, image_size)
        d = boxes.shape[1]
        return combine_directions(pairs_to_matrix(p, d), xp=jnp), pair_valid
