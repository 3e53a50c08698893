"""The embedded default: the built-in synthetic scenes and a small backbone that trains on a CPU.

python train.py --config=configs/synthetic.py --workdir=runs/synthetic
The scenes are generated on first use into data.root (default: cache/synthetic_default).
"""

from mtgrasp_jax.defaults import paper_config


def get_config():
    c = paper_config()
    d = c.data
    d.dataset = "synthetic"
    d.classes = "synthetic"
    d.root = "cache/synthetic_default"
    d.short_side = 320
    d.max_size = 320
    d.canvas = (320, 320)
    d.max_objects = 8
    d.max_grasps = 64
    d.num_workers = 0

    m = c.model
    m.box_convention = "continuous"   # 0-based continuous pixels (the paper configs: the authors')
    b = m.backbone
    b.depth = "tiny"
    b.style = "torchvision"
    b.stage_sizes = (1, 1, 1)
    b.base_width = 16
    b.frozen_stages = ()
    b.norm = "group"          # trained from scratch: an identity FrozenBN would not normalise
    b.conv5_blocks = 1
    b.stem_pool = "pytorch"
    m.rpn.hidden = 128
    # Half-octave anchors and the boxes' aspect ratios, fitted to the scenes' box sizes
    # (the figures: docs/experiments.md, "Figures behind the default's settings").
    m.rpn.scales = (2.83, 4.0, 5.66, 8.0, 11.3)
    m.rpn.ratios = (0.33, 0.5, 1.0, 2.0, 3.0)
    # ATSS-style extra positives: each object's 8 best anchors reaching IoU 0.5 (thin bars
    # otherwise get one positive anchor; docs/experiments.md).
    m.rpn.positive_top_k = 8
    m.rpn.top_k_min_iou = 0.5
    # Label every anchor, also those over the image's edge (Detectron2's rule; the paper's
    # code ignores them): two anchor shapes never lie inside this canvas, and under the paper's
    # rule their untrained boxes crowd out the proposals (docs/experiments.md).
    m.rpn.allowed_border = -1.0
    m.rpn.min_size = 1.0
    m.rpn.pre_nms_train = 2000
    m.rpn.post_nms_train = 256
    m.rpn.pre_nms_test = 1000
    m.rpn.post_nms_test = 100
    m.roi.pool_mode = "align"        # torchvision RoIAlign, sampling ratio 2
    m.roi.batch_per_image = 32
    m.roi.fg_fraction = 0.5
    m.roi.bg_iou_lo = 0.1      # negatives overlap an object (part boxes: "bar" on an L's arm)
    # Light RoI heads (not the paper's conv5 copies): cheaper per step on a CPU, and they
    # learn the shapes faster (docs/experiments.md).
    m.roi.head = "mlp"
    m.roi.mlp_dims = (512, 512)
    m.grasp.head_width = 64
    m.grasp.trunk_norm = "none"        # biased convs, no BatchNorm (trained from scratch)
    m.grasp.anchor_size = 12.0
    m.grasp.clamp_centres = False      # grasp targets and loss: the project's rules, not the
    m.grasp.mining = "batch"           # authors' (perception/grasp.py)
    m.grasp.reg_norm = "batch"
    m.relation.max_objects = 5
    m.relation.hidden = (256, 256)
    m.relation.mlp_norm = "none"       # fc -> ReLU, He-initialised
    m.relation.head = "mlp"
    m.relation.pool_mode = "roi"      # the object pooling (RoIAlign)
    m.relation.mlp_dims = (512,)
    m.relation.box_masks = True
    m.relation.pixel_size = 24       # the overlap-comparison branch (reasoning/pair_cues.py)
    m.relation.region_stats = True   # the same comparison on the union RoI's C4 features
    m.relation.online_after_steps = 2400  # own-detection pairs, and model.dedup, from here on
    m.relation.online_source = "sampled_rois"     # pairs of the sampled RoIs' detections,
    m.relation.online_match = "same_class_iou"    # matched to a same-class GT at IoU >= 0.5
    # The learned suppression of cross-class duplicates ("bar" on an L-shape's arm): the
    # extra detections that the top-k positives bring are what it removes (docs/experiments.md).
    m.dedup.enabled = True
    m.test.max_detections = 20
    m.test.score_threshold = 0.01
    m.test.refine_boxes = True       # a second object-head pass on its own boxes

    t = c.train
    t.batch_size = 4
    t.num_steps = 4400          # the nominal schedule (about 30 minutes at 2.4 steps/s) ...
    t.max_minutes = 30.0        # the budget on a 2-core CPU; stops (and saves) there
    t.fit_to_budget = True      # ... scaled to what fits the 30 minutes on this machine
    t.lr = 0.02
    t.lr_schedule = "cosine"    # one decay over the run (at 80% of it the lr is down to 10%)
    t.warmup_steps = 100
    t.grad_clip = 10.0
    t.checkpoint_every = 250
    t.log_every = 10
    return c
