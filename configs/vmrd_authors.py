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
    return c
