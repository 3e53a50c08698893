"""configs/vmrd_authors.py's input scale: short side 800 with no cap on the long side (their
yml ``SCALES: [800,]``; ``prep_im_for_blob`` has the ``MAX_SIZE`` cap commented out), on a
canvas that VMRD's 4:3 images fill; configs/vmrd.py keeps the paper's 600 / 1000."""

import numpy as np

from configs import get_config
from mtgrasp_jax.data.augment import resize_and_pad, resize_scale


def test_a_vmrd_image_fills_the_canvas_at_short_side_800():
    d = get_config("vmrd_authors").data
    assert (d.short_side, tuple(d.canvas)) == (800, (800, 1067))
    image = np.zeros((756, 1008, 3), np.uint8)           # VMRD's image size (h, w)
    canvas, _, _, scale, size = resize_and_pad(image, np.zeros((0, 4)), np.zeros((0, 5)),
                                               d.short_side, d.max_size, tuple(d.canvas))
    assert scale == 800 / 756 and size == (800, 1067) and canvas.shape == (800, 1067, 3)
    p = get_config("vmrd").data
    assert (p.short_side, p.max_size) == (600, 1000)
    assert resize_scale(756, 1008, p.short_side, p.max_size, tuple(p.canvas)) == 600 / 756


def test_the_long_side_is_never_capped():
    """Without the canvas's bound, the short side reaches 800 at every aspect ratio the reader
    accepts (the paper's 1000 cap would stop a 1:2 image at 500)."""
    d = get_config("vmrd_authors").data
    rng = np.random.default_rng(0)
    for _ in range(50):
        h = int(rng.integers(100, 1500))
        w = int(h * rng.uniform(1.0, 8192 / 800))          # long side after resize <= 8192
        big = (10**6, 10**6)
        assert resize_scale(h, w, d.short_side, d.max_size, big) == 800 / h, (h, w)
    assert resize_scale(500, 1000, 800, 1000, (10**6, 10**6)) == 1.0   # the paper's cap
