"""``geometry.boxes.BoxConvention``: each method is its convention's function, bit for bit, on
NumPy and under jit; the config names map to the two conventions; it is a static jit argument."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtgrasp_jax.geometry import boxes as box_ops
from mtgrasp_jax.geometry.boxes import CONTINUOUS, PY_FASTER_RCNN, BoxConvention


def _boxes(rng, n):
    xy = rng.uniform(0, 80, (n, 2))
    return np.concatenate([xy, xy + rng.uniform(-2, 40, (n, 2))], -1).astype(np.float32)


def test_named_and_hashable():
    assert BoxConvention.named("continuous") is CONTINUOUS
    assert BoxConvention.named("py_faster_rcnn") is PY_FASTER_RCNN
    with pytest.raises(ValueError, match="'plus_one'"):
        BoxConvention.named("plus_one")
    assert len({CONTINUOUS, PY_FASTER_RCNN, BoxConvention("continuous", False)}) == 2


def test_methods_are_the_functions_bit_for_bit():
    rng = np.random.default_rng(0)
    a, b = _boxes(rng, 30), _boxes(rng, 20)
    va = rng.uniform(size=30) < 0.8
    d = rng.normal(0, 0.5, (30, 4)).astype(np.float32)
    stds = (0.1, 0.1, 0.2, 0.2)
    plain = dict(area=box_ops.area(a), iou=box_ops.pairwise_iou(a, b, va),
                 enc=box_ops.encode(a, b[:1], stds), dec=box_ops.decode(d, a, stds),
                 clip=box_ops.clip_to_image(a, 50.0, 60.0), w=a[:, 2] - a[:, 0],
                 h=a[:, 3] - a[:, 1], inside=a[:, 2] <= 60.0)
    incl = dict(area=box_ops.area_plus_one(a), iou=box_ops.pairwise_iou_plus_one(a, b, va),
                enc=box_ops.encode_plus_one(a, b[:1], stds),
                dec=box_ops.decode_plus_one(d, a, stds),
                clip=box_ops.clip_to_image_plus_one(a, 50.0, 60.0), w=a[:, 2] - a[:, 0] + 1,
                h=a[:, 3] - a[:, 1] + 1, inside=a[:, 2] < 60.0)
    for conv, want in ((CONTINUOUS, plain), (PY_FASTER_RCNN, incl)):
        got = dict(area=conv.area(a), iou=conv.pairwise_iou(a, b, va),
                   enc=conv.encode(a, b[:1], stds), dec=conv.decode(d, a, stds),
                   clip=conv.clip(a, 50.0, 60.0), w=conv.width(a), h=conv.height(a),
                   inside=conv.ends_inside(a[:, 2], 60.0))
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=f"{conv.name} {k}")
    # the two really differ: the "+1" sizes change every IoU of overlapping boxes
    assert not np.array_equal(plain["iou"], incl["iou"])


def test_static_jit_argument():
    rng = np.random.default_rng(1)
    a, b = _boxes(rng, 5), _boxes(rng, 4)
    fn = jax.jit(lambda x, y, convention: convention.pairwise_iou(x, y, xp=jnp),
                 static_argnames="convention")
    for conv in (CONTINUOUS, PY_FASTER_RCNN):
        np.testing.assert_allclose(np.asarray(fn(a, b, convention=conv)),
                                   conv.pairwise_iou(a, b), rtol=1e-6)
