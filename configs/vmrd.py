"""The paper's setting: VMRD, ResNet-101, short side 600, batch 2, 12x12 anchors, lr 1e-3.

python train.py --config=configs/vmrd.py --config.data.root=/path/to/VMRD --workdir=runs/vmrd

Where the paper is silent and only the authors' code decides, their rules:

* grasp targets and loss (perception/grasp.py): a ground-truth grasp centre outside its RoI is
  clamped onto the RoI's border and matched; hard negatives mined per RoI (3 x its positives);
  the regression loss per RoI ``2 sum / (4 P_r + 1)``, averaged over the foreground RoIs.
"""

from mtgrasp_jax.defaults import paper_config


def get_config():
    c = paper_config()
    c.model.grasp.clamp_centres = True
    c.model.grasp.mining = "per_roi"
    c.model.grasp.reg_norm = "per_roi"
    return c
