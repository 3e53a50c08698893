"""The synthetic scene generator: deterministic, clean under check, relations by construction."""

import json

import numpy as np
import pytest

from mtgrasp_jax.data import synthetic as S
from mtgrasp_jax.data import vmrd
from mtgrasp_jax.geometry.grasps import rect_to_corners
from mtgrasp_jax.labels import CHILD, NONE, PARENT


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_deterministic_and_independent_of_workers(tmp_path):
    kw = dict(num_train=5, num_test=2, image_size=(96, 112), seed=3)
    a = S.ensure_dataset(tmp_path / "a", workers=1, **kw)
    b = S.ensure_dataset(tmp_path / "b", workers=2, **kw)
    fa, fb = _files(a), _files(b)
    assert len(fa) == 4 * 7 + 2 + 1 and fa == fb  # xml, jpg, grasps, masks; splits; manifest
    c = S.ensure_dataset(tmp_path / "c", workers=1, **{**kw, "seed": 4})
    assert _files(c)["JPEGImages/000000.jpg"] != fa["JPEGImages/000000.jpg"]
    # No temporary siblings are left behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "c"]


def test_reuse_regenerate_and_refuse(tmp_path):
    root = tmp_path / "syn"
    S.ensure_dataset(root, num_train=3, num_test=1, image_size=(96, 96), workers=1)
    marker = root / "JPEGImages" / "000000.jpg"
    mtime = marker.stat().st_mtime_ns
    S.ensure_dataset(root, num_train=3, num_test=1, image_size=(96, 96), workers=1)
    assert marker.stat().st_mtime_ns == mtime  # reused
    S.ensure_dataset(root, num_train=2, num_test=1, image_size=(96, 96), workers=1)
    m = json.loads((root / S.MANIFEST).read_text())
    assert m["num_train"] == 2
    assert (root / "ImageSets/Main/trainval.txt").read_text().split() == ["000000", "000001"]
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a synthetic dataset"):
        S.ensure_dataset(other, num_train=1, num_test=1, image_size=(96, 96), workers=1)
    assert (other / "notes.txt").read_text() == "keep me"


def test_check_passes_with_no_problems(synthetic_root, capsys):
    assert vmrd.main(["check", str(synthetic_root), "--classes", "synthetic"]) == 0
    out = capsys.readouterr().out
    assert "split trainval: 12 images (0 skipped)" in out and "problems: 0" in out


def test_records_are_consistent(synthetic_records):
    assert len(synthetic_records) == 12
    any_non_sequential = False
    for r in synthetic_records:
        n = r.num_objects
        assert 2 <= n <= 5
        assert (r.height, r.width) == (128, 128)
        rel = r.relations
        mirror = np.where(rel == PARENT, CHILD, np.where(rel == CHILD, PARENT, NONE))
        np.testing.assert_array_equal(rel.T, mirror)
        assert (np.diag(rel) == NONE).all()
        # Acyclic: repeatedly remove objects with nothing on top of them.
        on_top = rel == PARENT  # on_top[i, j]: j lies on i
        alive = np.ones(n, bool)
        for _ in range(n):
            leaves = alive & ~(on_top & alive[None, :]).any(axis=1)
            alive &= ~leaves
        assert not alive.any()
        assert len(set(r.node_ids.tolist())) == n
        any_non_sequential |= r.node_ids.tolist() != list(range(1, n + 1))
        # Every object has grasps; boxes and grasps lie inside the image.
        assert set(r.grasp_owner.tolist()) == set(range(n))
        assert (r.boxes[:, :2] >= 0).all() and (r.boxes[:, 2] <= 128).all()
        assert (r.boxes[:, 2:] > r.boxes[:, :2]).all()
        c = rect_to_corners(r.grasps.astype(np.float64))
        assert c.min() >= -0.1 and c.max() <= 128.1
        assert (r.grasps[:, 2] > r.grasps[:, 3] * 0.5).all()
    assert any_non_sequential


def test_stacks_are_common_and_relations_follow_masks():
    with_stack = 0
    for i in range(12):
        img, objs, rel, node_ids = S.generate_scene(np.random.SeedSequence([0, 0, i]),
                                                    (320, 320), 2, 5)
        assert img.shape == (320, 320, 3) and img.dtype == np.uint8
        for a in range(len(objs)):
            for b in range(a + 1, len(objs)):
                overlap = bool(np.any(objs[a].mask & objs[b].mask))
                assert (rel[a, b] == PARENT) == overlap  # the earlier one is below
                assert rel[b, a] == (CHILD if overlap else NONE)
            # Boxes are the full extent of the mask.
            ys, xs = np.nonzero(objs[a].mask)
            assert objs[a].bbox == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
            # At least half of every object stays visible.
            above = np.zeros_like(objs[a].mask)
            for b in range(a + 1, len(objs)):
                above |= objs[b].mask
            visible = np.count_nonzero(objs[a].mask & ~above)
            assert visible >= S.MIN_VISIBLE_FRACTION * objs[a].area
        with_stack += bool((rel == PARENT).any())
    assert with_stack >= 8


def test_classes():
    assert S.SYNTHETIC_CLASSES[0] == "__background__"
    assert len(S.SYNTHETIC_CLASSES) >= 9 and len(set(S.SYNTHETIC_CLASSES)) == len(
        S.SYNTHETIC_CLASSES)
    with pytest.raises(ValueError):
        S.ensure_dataset("/nonexistent/never", max_objects=10)
