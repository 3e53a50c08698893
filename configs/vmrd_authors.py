"""configs/vmrd.py with the authors' test-time quirks, for scoring their checkpoints as they did.

python -m mtgrasp_jax.weights import-authors CKPT.pth --out runs/authors \
    --config configs/vmrd_authors.py
python evaluate.py --ckpt runs/authors --protocol authors

* relations: one direction per pair, the one whose first object comes first in class-major
  order (class index, then score), as their test code returns (``test.relation_directions``);
  configs/vmrd.py averages both directions;
* grasps: their decoding, ``deltas * 0.4 + 0.4`` (the std added where the mean 0 belongs), no
  bound on dw / dh, theta not wrapped (``grasp.decode``); configs/vmrd.py decodes as trained.
"""

from mtgrasp_jax.defaults import paper_config


def get_config():
    c = paper_config()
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
