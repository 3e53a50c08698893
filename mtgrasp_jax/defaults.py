"""The paper's defaults (SPEC section 3) as one ml_collections ConfigDict.

``configs/*.py`` start from :func:`paper_config` and override what their experiment changes;
dotted command-line overrides (``--config.train.lr=0.002``) work on every field.
"""

from __future__ import annotations

import ml_collections


def paper_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0

    c.data = d = ml_collections.ConfigDict()
    d.dataset = "vmrd"              # "vmrd" (a local copy at data.root) or "synthetic"
    d.root = ""                     # VMRD root; for synthetic, the cache dir ("" = default)
    d.classes = "vmrd"              # "vmrd" or "synthetic": the class list
    d.train_split = "trainval"
    d.test_split = "test"
    d.short_side = 600
    d.max_size = 1000
    d.canvas = (608, 800)           # fixed (H, W), a multiple of 16; images always fit into it
    d.max_objects = 20
    d.max_grasps = 100
    d.augment_flip = True
    d.augment_rot90 = True
    d.augment_photometric = True
    d.object_masks = False          # training batches carry the scenes' object masks (Masks/,
                                    # synthetic scenes only; for model.mask)
    d.num_workers = 2
    d.strict = True
    d.synthetic = s = ml_collections.ConfigDict()
    s.num_train = 3000
    s.num_test = 300
    s.image_size = (320, 320)
    s.min_objects = 2
    s.max_objects = 5
    s.seed = 0

    c.model = m = ml_collections.ConfigDict()
    m.dtype = "float32"
    m.backbone_weights = ""         # a file from `python -m mtgrasp_jax.weights convert`
    m.backbone = b = ml_collections.ConfigDict()
    b.depth = "101"             # "101", "50", "18" or "tiny"
    b.style = "caffe"
    b.frozen_stages = ("stem", "layer1")
    b.norm = "frozen_bn"            # "frozen_bn" (pretrained, the paper) or "group" (from scratch)
    b.stage_sizes = ()              # only for custom small backbones
    b.base_width = 64
    b.conv5_blocks = 3
    b.feature_stride = 16           # C4 stride; 8: layer3 keeps its input resolution (not in
                                    # the paper: finer RoI features for small objects)
    m.rpn = r = ml_collections.ConfigDict()
    r.base_size = 16
    r.scales = (8, 16, 32)
    r.ratios = (0.33, 0.5, 1.0, 2.0, 3.0)
    r.hidden = 512
    r.positive_iou = 0.7
    r.negative_iou = 0.3
    r.allowed_border = 0.0          # px an anchor may cross the image edge and be labelled
                                    # (the paper's code: 0); < 0: all anchors (Detectron2)
    r.positive_top_k = 0            # > 0: each object's k best anchors (IoU >= negative_iou)
                                    # are positives too (ATSS-style; not in the paper)
    r.top_k_min_iou = 0.3           # the IoU those must reach (below it: never positive)
    r.batch_per_image = 256
    r.fg_fraction = 0.5
    r.pre_nms_train = 12000
    r.post_nms_train = 2000
    r.pre_nms_test = 6000
    r.post_nms_test = 300
    r.nms_iou = 0.7
    r.min_size = 1.0
    m.roi = o = ml_collections.ConfigDict()
    o.pool_size = 7
    o.sampling_ratio = 2
    o.aligned = False
    o.batch_per_image = 256
    o.fg_fraction = 0.25
    o.fg_iou = 0.5
    o.bg_iou_hi = 0.5
    o.bg_iou_lo = 0.0
    o.box_stds = (0.1, 0.1, 0.2, 0.2)
    o.cls_loss = "softmax"          # "sigmoid" (not in the paper): one-vs-rest per class, a RoI
                                    # is positive for every class whose GT it overlaps by
                                    # fg_iou, so two objects sharing a box both score high
    o.sigmoid_prior = 0.05          # "sigmoid": initial probability of each class
    o.balance_fg = False            # True (not in the paper): foreground RoIs sampled GT object
                                    # by GT object in turns, not uniformly (targets.roi_targets)
    o.head = "conv5"                # RoI features: "conv5" (paper: layer4 copy + mean) or "mlp"
    o.mlp_dims = (512, 512)         # widths of the "mlp" RoI head (flattened pooled C4 -> fc)
    o.context_scale = 0.0           # > 0 ("mlp" only): also pool the box scaled by this (not
                                    # in the paper: the object head sees the surroundings)
    o.pixel_size = 0                # > 0 ("mlp" only): also the RoI's RGB pixels at this size
    o.pixel_widths = (16, 32, 32)   # through these convs (stride 1, then 2; heads.RoIPixelBranch)
    m.grasp = g = ml_collections.ConfigDict()
    g.k = 4
    g.anchor_size = 12.0
    g.std = 0.4
    g.neg_ratio = 3
    g.head_width = 256
    g.top_n = 3
    g.max_rois = 0                  # > 0: the grasp head trains on at most this many of
                                    # each image's foreground RoI slots (0: all of them)
    m.relation = rel = ml_collections.ConfigDict()
    rel.max_objects = 10            # relation slots (pairs: D(D-1)); VMRD has <= 5 objects
    rel.hidden = (2048, 2048)
    rel.head = "conv5"              # o1 / o2 / union features: "conv5" (paper OP2L) or "mlp"
    rel.mlp_dims = (512,)           # widths of each "mlp" branch
    rel.box_masks = False           # tell the union branch where o1 and o2 lie (not in paper)
    rel.pixel_size = 0              # > 0: compare the overlap's pixels with each object's, on
    rel.pixel_widths = (16, 32)     # the union crop at this size (heads.PairPixelBranch; not
    rel.pixel_embed = 32            # in the paper): conv widths, embedding channels,
    rel.pixel_dims = (64,)          # fc widths
    rel.pixel_source = "image"      # what it pools: "image" (RGB) or "stem" (backbone stem)
    rel.region_stats = False        # the same comparison on the union RoI's C4 features
    rel.region_embed = 32           # (heads.RegionStatsBranch; not in the paper): 1x1 conv
    rel.region_dims = (64,)         # channels, fc widths
    rel.gated_regions = False       # both branches: learned per-cell region weights and a
                                    # cell-by-cell overlap comparison (heads.region_comparison)
    rel.online_after_steps = 2500   # from this step on, also train on pairs of own detections
    rel.score_threshold = 0.5
    m.mask = mk = ml_collections.ConfigDict()  # object masks (not in the paper): each
    mk.enabled = False              # object's full and visible mask (heads.ObjectMaskHead,
    mk.widths = (64, 64)            # trained on data.object_masks) and, per relation pair,
    mk.pair_grid = 16               # where the two overlap and who is seen there
                                    # (heads.mask_pair_features on a grid of the union box)
    mk.train_rois = 0               # also train the head on this many foreground RoI slots
                                    # per image (0: only on the relation head's GT slots)
    mk.pixels = False               # the head also sees the box's pixels at its output grid
                                    # (relation.pixel_source: RGB or the stem's features)
    m.semantic = sm = ml_collections.ConfigDict()  # a dense auxiliary task (not in the
    sm.enabled = False              # paper): the class of the object seen at each stride-8
    sm.widths = (32, 32)            # cell (heads.SemanticHead on layer2 + C4, trained on
                                    # data.object_masks); with feed, its class probabilities
    sm.feed = True                  # join C4 as channels for every head
    m.dedup = dd = ml_collections.ConfigDict()  # learned duplicate suppression (model/dedup.py;
    dd.enabled = False              # not in the paper): rescores cross-class duplicates
    dd.max_detections = 10          # K: pairs among the first K detections (by score)
    dd.score_threshold = 0.3        # of both detections of a pair
    dd.obj_dim = 256
    dd.dims = (256,)
    dd.match_iou = 0.5              # training labels: the evaluation's matching
    dd.label_iou = 0.3              # j's best GT (any class) must reach this to be i's duplicate
    m.test = t = ml_collections.ConfigDict()
    t.nms_iou = 0.3
    t.score_threshold = 0.01
    t.max_detections = 100
    t.refine_boxes = False          # a second object-head pass on its own boxes (not in paper)
    t.tta_views = 1                 # 2 / 4: average over flipped views (model/tta.py; not in paper)

    c.loss = lo = ml_collections.ConfigDict()
    lo.grasp_weight = 1.0           # lambda
    lo.relation_weight = 1.0        # beta
    lo.dedup_weight = 1.0           # model.dedup's loss (online phase only)
    lo.mask_weight = 1.0            # model.mask's loss
    lo.semantic_weight = 1.0        # model.semantic's loss
    lo.rpn_box_beta = 1.0 / 9.0     # smooth-L1 beta (sigma 3), as Faster R-CNN's RPN
    lo.rcnn_box_beta = 1.0

    c.train = tr = ml_collections.ConfigDict()
    tr.batch_size = 2
    tr.num_steps = 60000
    tr.optimizer = "sgd"            # the paper; "adamw" trains from-scratch models faster
    tr.lr = 1e-3
    tr.momentum = 0.9
    tr.weight_decay = 5e-4
    tr.lr_schedule = "step"         # the paper; "cosine": one decay to 0 at num_steps
    tr.lr_step = 20000              # "step": divide the lr by lr_gamma every lr_step steps
    tr.lr_gamma = 0.1
    tr.warmup_steps = 0
    tr.grad_clip = 0.0              # 0: off
    tr.checkpoint_every = 2000
    tr.keep_checkpoints = 3
    tr.log_every = 20
    tr.max_minutes = 0.0            # 0: no wall-clock limit; else stop (and save) after it
    tr.fit_to_budget = False        # fit num_steps (and the online phase's start) to
    tr.fit_calibration_steps = 30   # max_minutes from this many timed steps, keeping
    tr.fit_margin = 0.10            # this share of it free (training/budget.py: the early
                                    # timing was 4-7% below the steps' later pace)
    return c
