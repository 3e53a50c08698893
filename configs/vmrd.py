"""The paper's setting: VMRD, ResNet-101, short side 600, batch 2, 12x12 anchors, lr 1e-3.

python train.py --config=configs/vmrd.py --config.data.root=/path/to/VMRD --workdir=runs/vmrd
"""

from mtgrasp_jax.defaults import paper_config


def get_config():
    return paper_config()
