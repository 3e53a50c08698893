"""The grain pipeline on a small synthetic dataset: fixed shapes, exact resume, eval order."""

import numpy as np
import pytest

from mtgrasp_jax.data import pipeline as P
from mtgrasp_jax.data.record import BATCH_KEYS


@pytest.fixture()
def cfg():
    c = P.default_data_config()
    c.short_side = c.max_size = 96
    c.canvas = (96, 112)
    c.max_objects = 6
    c.max_grasps = 24
    return c


def test_default_config_keys():
    c = P.default_data_config()
    for k in ("short_side", "max_size", "canvas", "max_objects", "max_grasps", "augment_flip",
              "augment_rot90", "augment_photometric", "num_workers"):
        assert k in c
    assert tuple(c.canvas) == (320, 320) and c.num_workers == 0


def test_every_batch_has_identical_shapes(synthetic_records, cfg):
    B = 4
    it = iter(P.make_train_dataset(synthetic_records, cfg, batch_size=B, seed=1))
    first = None
    for _ in range(2 * len(synthetic_records) // B):  # two epochs
        b = next(it)
        assert tuple(b) == BATCH_KEYS
        sig = {k: (v.shape, v.dtype) for k, v in b.items()}
        if first is None:
            first = sig
        assert sig == first
        # Labels inside the resized image and consistent masks.
        h, w = b["image_size"][:, 0], b["image_size"][:, 1]
        assert (h <= 96).all() and (w <= 112).all()
        ov = b["object_valid"]
        assert (b["boxes"][..., 2][ov] <= np.repeat(w, 6).reshape(B, 6)[ov] + 1e-3).all()
        assert (b["classes"][ov] > 0).all() and (b["classes"][~ov] == 0).all()
        owners = b["grasp_owner"][b["grasp_valid"]]
        bi = np.nonzero(b["grasp_valid"])[0]
        assert ov[bi, owners].all()
        assert b["image"][~np.zeros((B, 96, 112), bool)].max() <= 255
    assert first["image"] == ((B, 96, 112, 3), np.dtype(np.float32))
    assert first["boxes"] == ((B, 6, 4), np.dtype(np.float32))
    assert first["relations"] == ((B, 6, 6), np.dtype(np.int32))
    assert first["grasps"] == ((B, 24, 5), np.dtype(np.float32))
    assert first["object_valid"][1] == np.dtype(bool)
    assert first["index"] == ((B,), np.dtype(np.int32))


def test_state_restore_reproduces_next_batch(synthetic_records, cfg):
    ds = P.make_train_dataset(synthetic_records, cfg, batch_size=3, seed=7)
    it = iter(ds)
    for _ in range(5):
        next(it)
    state = it.get_state()
    expected = [next(it) for _ in range(2)]
    it2 = iter(P.make_train_dataset(synthetic_records, cfg, batch_size=3, seed=7))
    it2.set_state(state)
    for e in expected:
        got = next(it2)
        for k in BATCH_KEYS:
            np.testing.assert_array_equal(got[k], e[k], err_msg=k)
    # A different seed gives a different stream.
    other = next(iter(P.make_train_dataset(synthetic_records, cfg, batch_size=3, seed=8)))
    first = next(iter(ds))
    assert not np.array_equal(other["image"], first["image"])


@pytest.mark.parametrize("count", [2, 4])
def test_process_shares_are_the_rows_of_one_global_batch(synthetic_records, cfg, count):
    # process p of N reads rows p*B/N .. (p+1)*B/N - 1 of the one-process stream's batches,
    # with the same augmentation; its state resumes its own share
    whole = iter(P.make_train_dataset(synthetic_records, cfg, batch_size=4, seed=3))
    shares = [iter(P.make_train_dataset(synthetic_records, cfg, batch_size=4, seed=3,
                                        process_index=p, process_count=count))
              for p in range(count)]
    for _ in range(3):
        batch, parts = next(whole), [next(s) for s in shares]
        assert all(len(part["index"]) == 4 // count for part in parts)
        for k in BATCH_KEYS:
            np.testing.assert_array_equal(np.concatenate([part[k] for part in parts]), batch[k],
                                          err_msg=k)
    state, expected = shares[1].get_state(), next(shares[1])
    again = iter(P.make_train_dataset(synthetic_records, cfg, batch_size=4, seed=3,
                                      process_index=1, process_count=count))
    again.set_state(state)
    np.testing.assert_array_equal(next(again)["image"], expected["image"])
    with pytest.raises(ValueError, match="cannot be split over 3 processes"):
        P.make_train_dataset(synthetic_records, cfg, batch_size=4, seed=3, process_index=0,
                             process_count=3)


def test_eval_dataset_in_order_without_augmentation(synthetic_records, cfg):
    batches = list(P.make_eval_dataset(synthetic_records, cfg))
    assert len(batches) == len(synthetic_records)
    assert [int(b["index"][0]) for b in batches] == list(range(len(synthetic_records)))
    for rec, b in zip(synthetic_records[:3], batches, strict=False):
        ex = P.example_from_record(rec, cfg, index=int(b["index"][0]))
        for k in BATCH_KEYS:
            np.testing.assert_array_equal(b[k][0], ex[k], err_msg=k)
        n = rec.num_objects
        np.testing.assert_allclose(b["boxes"][0, :n], rec.boxes * b["scale"][0], rtol=1e-5)
        np.testing.assert_array_equal(b["relations"][0, :n, :n], rec.relations)


def test_example_from_record_augment_needs_rng(synthetic_records, cfg):
    with pytest.raises(ValueError):
        P.example_from_record(synthetic_records[0], cfg, augment=True)
    ex = P.example_from_record(synthetic_records[0], cfg, rng=np.random.default_rng(0),
                               augment=True)
    assert ex["image"].shape == (96, 112, 3)
