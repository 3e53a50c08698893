"""configs/vmrd.py as the authors' code runs, where the paper's text and their code disagree:
their training schedule and input scale, and their test-time quirks for scoring their
checkpoints as they did.

python -m mtgrasp_jax.weights import-authors CKPT.pth --out runs/authors \
    --config configs/vmrd_authors.py
python evaluate.py --ckpt runs/authors --protocol authors

Training (their yml, ``cfgs/vmrdcompv1_all_in_one_res101.yml``, and ``trainval_net.py``):

* lr x0.1 after the updates 200001 and 400002 (``train.lr_schedule = "multistep"``; the paper:
  divided by 10 every 20000 iterations, configs/vmrd.py) over 507,960 steps: 30 epochs of
  4233 images x 8 flip / rotation copies at batch 2 (their loader's roidb; inferred, the paper
  gives no length);
* input scale: short side 800 and no cap on the long side (``data.max_size`` at the largest
  side the reader accepts), on a canvas that VMRD's 4:3 images fill (800 x 1067); the paper's
  text (and configs/vmrd.py): 600, long side at most 1000;
* relation labels as their loader reads them: a pair that only one object lists reads NONE
  from the other (``data.relation_labels = "one_sided"``); configs/vmrd.py mirrors it.

Test time:

* relations: one direction per pair, the one whose first object comes first in class-major
  order (class index, then score), as their test code returns (``test.relation_directions``);
  configs/vmrd.py averages both directions;
* grasps: their decoding, ``deltas * 0.4 + 0.4`` (the std added where the mean 0 belongs), no
  bound on dw / dh, theta not wrapped (``grasp.decode``); configs/vmrd.py decodes as trained.
"""

from configs import vmrd
from mtgrasp_jax.training.config_check import MAX_SIDE


def get_config():
    c = vmrd.get_config()
    t = c.train
    t.lr_schedule = "multistep"
    t.lr_boundaries = (200001, 400002)
    t.num_steps = 507960
    d = c.data
    d.short_side = 800
    d.max_size = MAX_SIDE
    d.canvas = (800, 1067)
    d.relation_labels = "one_sided"
    c.model.test.relation_directions = "class_major"
    c.model.grasp.decode = "authors"
    d = c.data
    d.crop = "keep_boxes"
    d.expand_prob = 0.5
    d.expand_max = 4.0
    d.expand_fill = (123.0, 117.0, 104.0)
    d.contrast = (0.5, 1.5)
    d.contrast_about = "zero"
    d.saturation = (0.5, 1.5)
    d.gray_prob = 0.0
    d.channel_swap_prob = 0.5
    d.clip_pixels = False
    return c
