"""The paper's setting: VMRD, ResNet-101, short side 600, batch 2, 12x12 anchors, lr 1e-3.

Where only the authors' code decides, it trains as their code does:

* online relation pairs: from the detections among the first 300 RPN proposals (their
  test-time detection), each matched to its highest-IoU ground-truth object of any class
  without a threshold (``model.relation.online_source`` / ``online_proposals`` /
  ``online_match``).

python train.py --config=configs/vmrd.py --config.data.root=/path/to/VMRD --workdir=runs/vmrd
"""

from mtgrasp_jax.defaults import paper_config


def get_config():
    c = paper_config()
    rel = c.model.relation
    rel.online_source = "proposals"
    rel.online_proposals = 300
    rel.online_match = "max_iou_any_class"
    return c
