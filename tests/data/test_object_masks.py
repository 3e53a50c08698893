"""The synthetic scenes' object masks (``Masks/``): file format, reader, augmentation, batches.

The boxes of the synthetic scenes are the full extent of each object's mask, so the bounding
box of bit k in a (possibly flipped, turned, resized) mask must be object k's box: that checks
the bit order against the XML order and that the masks move with the image.
"""

import numpy as np
import pytest

from mtgrasp_jax.data.pipeline import example_from_record, make_eval_dataset
from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.data.synthetic import write_object_masks


def _bit_boxes(packed, n):
    out = []
    for k in range(n):
        ys, xs = np.nonzero((packed >> k) & 1)
        out.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1] if len(xs) else [0, 0, 0, 0])
    return np.asarray(out, np.float32)


def test_write_and_load_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    masks = [rng.uniform(size=(9, 7)) < 0.4 for _ in range(11)]
    path = tmp_path / "m.png"
    write_object_masks(path, masks)
    rec = SceneRecord("x", "", 9, 7, np.zeros((11, 4), np.float32), np.ones(11, np.int32),
                      np.arange(11, dtype=np.int32), np.zeros((0, 5), np.float32),
                      np.zeros(0, np.int32), np.full((11, 11), 2, np.int32), str(path))
    packed = rec.load_masks()
    assert packed.dtype == np.uint16 and packed.shape == (9, 7)
    for k, m in enumerate(masks):
        np.testing.assert_array_equal(((packed >> k) & 1).astype(bool), m)
    with pytest.raises(ValueError, match="at most 16"):
        write_object_masks(tmp_path / "n.png", masks * 2)
    wrong = SceneRecord("x", "", 8, 7, rec.boxes, rec.classes, rec.node_ids, rec.grasps,
                        rec.grasp_owner, rec.relations, str(path))
    with pytest.raises(ValueError, match="expected the image's 8x7"):
        wrong.load_masks()
    none = SceneRecord("y", "", 9, 7, rec.boxes, rec.classes, rec.node_ids, rec.grasps,
                       rec.grasp_owner, rec.relations)
    with pytest.raises(ValueError, match="image y: no object mask file"):
        none.load_masks()


def test_generated_masks_match_the_boxes_and_the_stacking(synthetic_records):
    from mtgrasp_jax.labels import CHILD, NONE, PARENT

    for rec in synthetic_records:
        packed = rec.load_masks()
        np.testing.assert_array_equal(_bit_boxes(packed, rec.num_objects), rec.boxes)
        assert int(packed.max()) < 2 ** rec.num_objects
        # Objects that overlap are related (one lies on the other), and the others are not.
        for i in range(rec.num_objects):
            for j in range(i + 1, rec.num_objects):
                both = np.count_nonzero((packed >> i) & (packed >> j) & 1)
                related = rec.relations[i, j] != NONE
                assert related == (both > 0), (rec.image_id, i, j, both)
                if related:
                    assert {rec.relations[i, j], rec.relations[j, i]} == {PARENT, CHILD}


def test_augmented_examples_carry_masks_that_move_with_the_image(synthetic_records):
    from configs_loader import load_config

    cfg = load_config("synthetic").data
    cfg.short_side = cfg.max_size = 160    # 128 px scenes scaled by 1.25 into the canvas
    cfg.canvas = (160, 176)
    cfg.max_objects = 8
    rng = np.random.default_rng(4)
    for rec in synthetic_records[:6]:
        for _ in range(3):
            ex = example_from_record(rec, cfg, rng=rng, augment=True, masks=True)
            assert ex["masks"].shape == (160, 176) and ex["masks"].dtype == np.uint16
            n = rec.num_objects
            # Nearest-neighbour resizing moves an edge by at most a pixel of the canvas.
            np.testing.assert_allclose(_bit_boxes(ex["masks"], n), ex["boxes"][:n], atol=1.26)
            assert not np.any(ex["masks"][:, 161:]) and not np.any(ex["masks"][161:])
    # Unscaled, the match is exact.
    cfg.short_side = cfg.max_size = 128
    cfg.canvas = (128, 128)
    ex = example_from_record(synthetic_records[0], cfg, rng=np.random.default_rng(5),
                             augment=True, masks=True)
    n = synthetic_records[0].num_objects
    np.testing.assert_array_equal(_bit_boxes(ex["masks"], n), ex["boxes"][:n])


def test_the_random_draws_do_not_depend_on_the_masks(synthetic_records):
    from configs_loader import load_config

    cfg = load_config("synthetic").data
    cfg.short_side = cfg.max_size = 128
    cfg.canvas = (128, 128)
    rec = synthetic_records[1]
    a = example_from_record(rec, cfg, rng=np.random.default_rng(9), augment=True, masks=True)
    b = example_from_record(rec, cfg, rng=np.random.default_rng(9), augment=True)
    assert "masks" not in b
    for k in b:
        np.testing.assert_array_equal(a[k], b[k])


def test_only_training_batches_read_masks(synthetic_records):
    from configs_loader import load_config

    cfg = load_config("synthetic").data
    cfg.object_masks = True
    batch = next(iter(make_eval_dataset(synthetic_records[:1], cfg)))
    assert "masks" not in batch
