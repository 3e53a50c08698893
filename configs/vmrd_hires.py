"""The paper's high-resolution setting: short side 800 (canvas 800x1067, what VMRD's 4:3 images
fill; the authors do not cap the long side).

Other anchor sizes by override: --config.model.grasp.anchor_size=24
"""

from configs import vmrd


def get_config():
    c = vmrd.get_config()
    c.data.short_side = 800
    c.data.max_size = 1334
    c.data.canvas = (800, 1067)
    return c
