"""The authors' augmentation options (configs/vmrd_authors.py) against NumPy transcriptions.

Their ``Augmentation_VMRD``: a random crop keeping every box, the photometric distortion, an
expand (p 0.5, x U(1, 4), filled with the pixel mean), a resize back to the input size; labels
move as points (boxes by their corners, grasps by their four corners). Random scenes, random
seeds; each checker is also shown to reject a broken rule.
"""

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from mtgrasp_jax.data import augment as A
from mtgrasp_jax.geometry.grasps import angle_difference, corners_to_rect, rect_to_corners

ROOT = Path(__file__).resolve().parents[2]
FILL = (123.0, 117.0, 104.0)


def _load_config(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "configs" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config()


def _scene(seed):
    """A random image (h, w, 3) uint8, boxes (N, 4) inside it, grasps (G, 5) near their owner
    box, and the owner of each grasp."""
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(24, 90)), int(rng.integers(24, 90))
    n = int(rng.integers(1, 6))
    x1 = rng.uniform(0, w - 2, n)
    y1 = rng.uniform(0, h - 2, n)
    x2 = np.minimum(x1 + rng.uniform(1, w, n), w)
    y2 = np.minimum(y1 + rng.uniform(1, h, n), h)
    boxes = np.stack([x1, y1, x2, y2], 1).astype(np.float32)
    g = int(rng.integers(1, 12))
    owner = rng.integers(0, n, g).astype(np.int32)
    b = boxes[owner].astype(np.float64)
    cx = rng.uniform(b[:, 0], b[:, 2])
    cy = rng.uniform(b[:, 1], b[:, 3])
    grasps = np.stack([cx, cy, rng.uniform(2, 20, g), rng.uniform(2, 10, g),
                       rng.uniform(-89.9, 90, g)], 1).astype(np.float32)
    image = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    return image, boxes, grasps, owner


def _authors_opts(**kw):
    base = dict(flip=False, rotate=False, photo=False, crop="keep_boxes", expand_prob=0.5,
                expand_max=4.0, expand_fill=FILL)
    base.update(kw)
    return A.AugmentOptions(**base)


# ----------------------------------------------------------------------------------------------
# The transcription (their RandomCropKeepBoxes / Expand / Resize, as point maps on the corners;
# the crop's right / bottom edge rounded up so that no box loses a pixel).


def _transcribe(image, boxes, grasps, seed, crop=True, expand_prob=0.5, expand_max=4.0):
    rng = np.random.default_rng(seed)
    img = np.asarray(image, np.float32)
    h0, w0 = img.shape[:2]
    pts_b = np.asarray(boxes, np.float64).reshape(-1, 2, 2)            # (N, 2 corners, xy)
    pts_g = rect_to_corners(np.asarray(grasps, np.float64))           # (G, 4, 2)
    if crop:
        xmin, ymin = boxes[:, 0].min(), boxes[:, 1].min()
        xmax, ymax = boxes[:, 2].max(), boxes[:, 3].max()
        xs = int(rng.uniform(0, xmin))
        ys = int(rng.uniform(0, ymin))
        xe = int(np.ceil(rng.uniform(xmax, w0)))
        ye = int(np.ceil(rng.uniform(ymax, h0)))
        img = img[ys:ye, xs:xe]
        pts_b = pts_b - (xs, ys)
        pts_g = pts_g - (xs, ys)
    if expand_prob > 0 and rng.uniform() < expand_prob:
        h, w = img.shape[:2]
        ratio = rng.uniform(1, expand_max)
        left = rng.uniform(0, w * ratio - w)
        top = rng.uniform(0, h * ratio - h)
        big = np.zeros((int(h * ratio), int(w * ratio), 3), np.float32)
        big[:, :, :] = FILL
        big[int(top):int(top) + h, int(left):int(left) + w] = img
        img = big
        pts_b = pts_b + (int(left), int(top))
        pts_g = pts_g + (int(left), int(top))
    scaler = np.array([w0 / img.shape[1], h0 / img.shape[0]])
    if img.shape[:2] != (h0, w0):
        img = cv2.resize(img, (w0, h0))
    pts_b = pts_b * scaler
    pts_g = pts_g * scaler
    return img, pts_b.reshape(-1, 4), corners_to_rect(pts_g)


def _check_against(out, ref):
    (img, b, g), (rimg, rb, rg) = out, ref
    assert img.shape == rimg.shape
    np.testing.assert_allclose(img, rimg, atol=1e-2)
    np.testing.assert_allclose(b, rb, atol=1e-3)
    np.testing.assert_allclose(g[:, :4], rg[:, :4], atol=1e-3)
    assert np.abs(angle_difference(g[:, 4], rg[:, 4])).max() < 1e-2


def _check_consistent(boxes_in, grasps_in, owner, boxes_out, grasps_out, size):
    """Every box inside the image ``size`` and not empty, and each grasp's centre at the same
    relative place in its owner box (the point maps are axis-wise affine)."""
    h, w = size
    assert (boxes_out[:, 0] >= -1e-4).all() and (boxes_out[:, 1] >= -1e-4).all()
    assert (boxes_out[:, 2] <= w + 1e-3).all() and (boxes_out[:, 3] <= h + 1e-3).all()
    assert (boxes_out[:, 2] > boxes_out[:, 0]).all() and (boxes_out[:, 3] > boxes_out[:, 1]).all()

    def rel(b, g):
        o = b[owner].astype(np.float64)
        return (g[:, :2] - o[:, :2]) / (o[:, 2:] - o[:, :2])

    np.testing.assert_allclose(rel(boxes_out, grasps_out), rel(boxes_in, grasps_in), atol=1e-3)


SEEDS = range(40)


@pytest.mark.parametrize("expand_prob", [0.0, 0.5, 1.0])
def test_crop_expand_resize_match_the_transcription(expand_prob):
    expanded = 0
    for seed in SEEDS:
        image, boxes, grasps, owner = _scene(seed)
        out = A.random_augment(image, boxes, grasps, np.random.default_rng(seed),
                               options=_authors_opts(expand_prob=expand_prob))
        ref = _transcribe(image, boxes, grasps, seed, expand_prob=expand_prob)
        _check_against(out, ref)
        assert out[0].shape[:2] == image.shape[:2]     # resized back to the input size
        _check_consistent(boxes, grasps, owner, out[1], out[2], image.shape[:2])
        expanded += int((out[0] == np.float32(FILL)).all(axis=-1).any())
    if expand_prob == 1.0:
        assert expanded >= len(SEEDS) * 0.8


def test_crop_keeps_every_box_and_is_the_slice():
    for seed in range(200):
        image, boxes, grasps, owner = _scene(seed)
        img, b, g = A.crop_keep_boxes(image, boxes, grasps, np.random.default_rng(seed))
        _check_consistent(boxes, grasps, owner, b, g, img.shape[:2])
        dx, dy = (boxes[0, :2] - b[0, :2]).round().astype(int)
        assert 0 <= dx <= boxes[:, 0].min() and 0 <= dy <= boxes[:, 1].min()
        np.testing.assert_array_equal(img, image[dy:dy + img.shape[0], dx:dx + img.shape[1]])
        np.testing.assert_allclose(g[:, :2], grasps[:, :2] - (dx, dy), atol=1e-4)
        np.testing.assert_allclose(g[:, 2:4], grasps[:, 2:4], atol=1e-4)


def test_crop_varies():
    """The crop is random within its bounds: both edges move over seeds."""
    image, boxes, grasps, _ = _scene(3)
    sizes = {A.crop_keep_boxes(image, boxes, grasps, np.random.default_rng(s))[0].shape[:2]
             for s in range(30)}
    assert len(sizes) > 5


def test_expand_fill_and_offsets():
    for seed in SEEDS:
        image, boxes, grasps, _ = _scene(seed)
        rng = np.random.default_rng(seed)
        img, b, g = A.expand(image, boxes, grasps, rng, prob=1.0, max_ratio=4.0, fill=FILL)
        h, w = image.shape[:2]
        left, top = (b[0, :2] - boxes[0, :2]).round().astype(int)
        ref = np.random.default_rng(seed)
        ref.uniform()
        ratio = ref.uniform(1, 4)
        assert (left, top) == (int(ref.uniform(0, w * ratio - w)),
                               int(ref.uniform(0, h * ratio - h)))
        assert img.shape == (int(h * ratio), int(w * ratio), 3)
        inside = np.zeros(img.shape[:2], bool)
        inside[top:top + h, left:left + w] = True
        assert (img[~inside] == np.float32(FILL)).all()
        np.testing.assert_array_equal(img[inside].reshape(h, w, 3), image)
        np.testing.assert_allclose(b, boxes + np.float32([left, top, left, top]), atol=1e-4)
        np.testing.assert_allclose(g[:, :2], grasps[:, :2] + (left, top), atol=1e-4)
        np.testing.assert_allclose(g[:, 2:], grasps[:, 2:], atol=1e-3)


def test_expand_probability():
    image, boxes, grasps, _ = _scene(0)
    n = 400
    hits = sum(A.expand(image, boxes, grasps, np.random.default_rng(s), prob=0.5)[0].shape
               != image.shape for s in range(n))
    assert abs(hits / n - 0.5) < 0.08


def test_resized_back_mean_outside_the_original():
    """After the resize back, pixels whose bilinear footprint lies outside the pasted image
    are the fill value."""
    for seed in SEEDS:
        image, boxes, grasps, _ = _scene(seed)
        opts = _authors_opts(crop="none", expand_prob=1.0)
        img, b, _ = A.random_augment(image, boxes, grasps, np.random.default_rng(seed),
                                     options=opts)
        h, w = image.shape[:2]
        # where the original lands: its box maps like the boxes do
        sx = (b[0, 2] - b[0, 0]) / (boxes[0, 2] - boxes[0, 0])
        sy = (b[0, 3] - b[0, 1]) / (boxes[0, 3] - boxes[0, 1])
        x0, y0 = b[0, 0] - boxes[0, 0] * sx, b[0, 1] - boxes[0, 1] * sy
        xs, ys = np.arange(w) + 0.5, np.arange(h) + 0.5
        far_x = (xs < x0 - 2 * sx) | (xs > x0 + w * sx + 2 * sx)
        far_y = (ys < y0 - 2 * sy) | (ys > y0 + h * sy + 2 * sy)
        far = far_y[:, None] | far_x[None, :]
        np.testing.assert_allclose(img[far], np.broadcast_to(FILL, img[far].shape), atol=1e-3)


# ----------------------------------------------------------------------------------------------
# The checkers reject broken rules.


def test_checkers_reject_broken_rules():
    image, boxes, grasps, owner = _scene(5)
    seed = 5
    ref = _transcribe(image, boxes, grasps, seed)
    out = A.random_augment(image, boxes, grasps, np.random.default_rng(seed),
                           options=_authors_opts())
    # grasps shifted but not scaled / boxes off by a pixel / image not the mean outside
    bad_g = out[2].copy()
    bad_g[:, 0] += 1.0
    bad_b = out[1].copy()
    bad_b[:, 2] += 1.0
    for broken in [(out[0], out[1], bad_g), (out[0], bad_b, out[2]), (out[0] + 1, out[1], out[2])]:
        with pytest.raises(AssertionError):
            _check_against(broken, ref)
    with pytest.raises(AssertionError):
        _check_consistent(boxes, grasps, owner, out[1], bad_g, image.shape[:2])
    cut = out[1].copy()
    cut[0, 2] = image.shape[1] + 1.0
    with pytest.raises(AssertionError):
        _check_consistent(boxes, grasps, owner, cut, out[2], image.shape[:2])
    empty = out[1].copy()
    empty[0, 2] = empty[0, 0]
    with pytest.raises(AssertionError):
        _check_consistent(boxes, grasps, owner, empty, out[2], image.shape[:2])


def test_their_truncated_crop_can_cut_a_box():
    """Why the crop's far edge is rounded up: truncating it (their ``int``) cuts boxes."""
    cut = 0
    for seed in range(200):
        _, boxes, _, _ = _scene(seed)
        rng = np.random.default_rng(seed)
        w = _scene(seed)[0].shape[1]
        rng.uniform(0, boxes[:, 0].min())
        rng.uniform(0, boxes[:, 1].min())
        cut += int(int(rng.uniform(boxes[:, 2].max(), w)) < boxes[:, 2].max())
    assert cut > 0


# ----------------------------------------------------------------------------------------------
# Photometric values.


def _photo(image, seed, brightness=0.0, hue=0.0, p_channel_swap=0.0, clip=False, **kw):
    base = dict(contrast=(1.0, 1.0), saturation=(1.0, 1.0), gray_prob=0.0,
                channel_swap_prob=p_channel_swap, contrast_about="zero", clip_pixels=clip)
    base.update(kw)
    return A.photometric(image, np.random.default_rng(seed), A.AugmentOptions(**base),
                         brightness=brightness, hue=hue)


def test_contrast_range_multiplies_and_is_not_clipped():
    rng = np.random.default_rng(0)
    g = rng.uniform(20, 250, (8, 8, 1)).astype(np.float32)
    image = np.repeat(g, 3, axis=2)                     # gray: the HSV part leaves it alone
    factors = []
    for seed in range(300):
        out = _photo(image, seed, contrast=(0.5, 1.5))
        ratio = out / image
        assert np.ptp(ratio) < 1e-3                     # pixels x one factor ("zero")
        factors.append(ratio.mean())
    f = np.array(factors)
    assert f.min() >= 0.5 - 1e-4 and f.max() <= 1.5 + 1e-4
    changed = f[np.abs(f - 1) > 1e-4]
    assert changed.min() < 0.55 and changed.max() > 1.45
    assert abs(len(changed) / len(f) - 0.5) < 0.1       # applied with p 0.5
    assert max(_photo(image, s, contrast=(0.5, 1.5)).max() for s in range(50)) > 255.0
    assert max(_photo(image, s, contrast=(0.5, 1.5), clip=True).max() for s in range(50)) <= 255.0
    # about the mean, the factor is not one multiplication
    out = next(o for o in (_photo(image, s, contrast=(0.5, 1.5), contrast_about="mean")
                           for s in range(20)) if np.abs(o - image).max() > 1)
    assert np.ptp(out / image) > 1e-2


def test_channel_permutation_probability():
    image = np.empty((4, 4, 3), np.float32)
    image[...] = (50.0, 100.0, 200.0)
    n = 2000

    def swapped(p):
        k = 0
        for seed in range(n):
            out = _photo(image, seed, p_channel_swap=p)
            assert sorted(out[0, 0].round(2)) == [50.0, 100.0, 200.0]
            k += int(not np.allclose(out[0, 0], image[0, 0], atol=1e-2))
        return k / n

    assert abs(swapped(0.5) - 0.5 * 5 / 6) < 0.04        # 5 of the 6 orders change it
    assert abs(swapped(0.1) - 0.1 * 5 / 6) < 0.03


def test_no_clipping_anywhere():
    rng = np.random.default_rng(1)
    image = rng.uniform(0, 255, (16, 16, 3)).astype(np.float32)
    lo, hi = np.inf, -np.inf
    for seed in range(100):
        out = _photo(image, seed, brightness=32.0, saturation=(0.5, 1.5), hue=18.0,
                     contrast=(0.5, 1.5))
        lo, hi = min(lo, out.min()), max(hi, out.max())
        clipped = _photo(image, seed, brightness=32.0, saturation=(0.5, 1.5), hue=18.0,
                         contrast=(0.5, 1.5), clip=True)
        assert clipped.min() >= 0.0 and clipped.max() <= 255.0
    assert lo < 0.0 and hi > 255.0


# ----------------------------------------------------------------------------------------------
# The configs and the pipeline.


def test_configs_turn_it_on_only_in_vmrd_authors():
    authors = A.augment_options(_load_config("vmrd_authors").data)
    assert authors == A.AugmentOptions(
        crop="keep_boxes", expand_prob=0.5, expand_max=4.0, expand_fill=FILL,
        contrast=(0.5, 1.5), contrast_about="zero", saturation=(0.5, 1.5), gray_prob=0.0,
        channel_swap_prob=0.5, clip_pixels=False)
    for name in ("vmrd", "synthetic"):
        assert A.augment_options(_load_config(name).data) == A.AugmentOptions()


def test_config_check_rejects_bad_values():
    from mtgrasp_jax.training.config_check import config_problem

    for field, value in [("crop", "random"), ("expand_prob", 1.5), ("expand_max", 0.5),
                         ("contrast", (1.5, 0.5)), ("saturation", (-1.0, 1.0)),
                         ("channel_swap_prob", -0.1), ("gray_prob", 2.0),
                         ("contrast_about", "median"),
                         ("expand_fill", (1.0, 2.0))]:
        c = _load_config("vmrd_authors")
        c.data[field] = value
        assert f"config.data.{field}" in (config_problem(c) or ""), field


def test_pipeline_example_with_the_authors_options():
    from mtgrasp_jax.data.pipeline import example_from_record
    from mtgrasp_jax.data.record import SceneRecord

    cfg = _load_config("vmrd_authors").data
    cfg.short_side, cfg.max_size, cfg.canvas = 64, 96, (64, 96)
    for seed in range(10):
        image, boxes, grasps, owner = _scene(seed)
        n = len(boxes)
        rec = SceneRecord("x", "", image.shape[0], image.shape[1], boxes,
                          np.ones(n, np.int32), np.arange(n, dtype=np.int32), grasps, owner,
                          np.zeros((n, n), np.int32))
        ex = example_from_record(rec, cfg, image=image, rng=np.random.default_rng(seed),
                                 augment=True)
        hs, ws = ex["image_size"]
        b = ex["boxes"][ex["object_valid"]]
        assert b.shape == (n, 4)
        assert (b[:, :2] >= -1e-3).all() and (b[:, 2] <= ws + 0.5).all()
        assert (b[:, 3] <= hs + 0.5).all()
        assert ex["image"].dtype == np.float32
