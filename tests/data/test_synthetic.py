"""The synthetic scene generator: deterministic, clean under check, relations by construction."""

import json
import shutil

import cv2
import numpy as np
import pytest

from mtgrasp_jax.data import synthetic as S
from mtgrasp_jax.data import vmrd, vmrd_check
from mtgrasp_jax.data.synthetic_shapes import MIN_VISIBLE_FRACTION
from mtgrasp_jax.geometry.grasps import rect_to_corners
from mtgrasp_jax.labels import CHILD, NONE, PARENT, SYNTHETIC_CLASSES, VMRD_CLASSES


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
    assert vmrd_check.main(["check", str(synthetic_root), "--classes", "synthetic"]) == 0
    out = capsys.readouterr().out
    assert "split trainval: 12 images (0 skipped)" in out and "problems: 0" in out


def test_check_recognises_the_built_in_scenes_by_their_manifest(synthetic_root, capsys):
    assert S.is_synthetic_root(synthetic_root)
    assert vmrd.default_class_list(synthetic_root) == "synthetic"
    assert vmrd_check.main(["check", str(synthetic_root)]) == 0
    out = capsys.readouterr().out
    assert "split trainval: 12 images (0 skipped)" in out and "problems: 0" in out
    assert "unknown class" not in out


def _hint(root, other_title, other):
    return f"every class in {root} is a {other_title} class: use --classes {other}"


def test_check_with_the_vmrd_list_says_so_in_one_line(synthetic_root, tmp_path, capsys):
    # Asked for explicitly, and for a copy of the scenes without its manifest (the default is
    # then vmrd): one line names the right list instead of a problem per object.
    copy = tmp_path / "copy"
    shutil.copytree(synthetic_root, copy)
    (copy / S.MANIFEST).unlink()
    assert not S.is_synthetic_root(copy) and vmrd.default_class_list(copy) == "vmrd"
    for root, argv in ((synthetic_root, ["--classes", "vmrd"]), (copy, [])):
        assert vmrd_check.main(["check", str(root), *argv]) == 1
        captured = capsys.readouterr()
        lines = captured.out.splitlines()
        assert lines[-1] == _hint(root, "synthetic-scenes", "synthetic")
        assert "split trainval: 0 images (12 skipped)" in captured.out
        assert "unknown class" not in captured.out + captured.err
        assert len(lines) == 7, lines  # 2 splits, objects, classes, one-sided, problems, hint
        assert lines[-2].startswith("problems: ") and int(lines[-2].split()[1]) >= 16


def test_show_with_the_wrong_list_names_the_right_one(synthetic_root, tmp_path, capsys):
    out = tmp_path / "x.png"
    assert vmrd_check.main(["show", str(synthetic_root), "--id", "000001", "--classes", "vmrd",
                      "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith(_hint("image 000001", "synthetic-scenes",
                                                   "synthetic"))
    assert "unknown class" in err[0] and not out.exists()


def test_wrong_class_list_only_when_every_name_is_in_the_other_list():
    assert vmrd_check.wrong_class_list("R", {"disc", "bar"}, VMRD_CLASSES) == _hint(
        "R", "synthetic-scenes", "synthetic")
    assert vmrd_check.wrong_class_list("R", {"apple", "pen"}, SYNTHETIC_CLASSES) == _hint(
        "R", "VMRD", "vmrd")
    assert vmrd_check.wrong_class_list("R", {"disc", "bar"}, SYNTHETIC_CLASSES) is None  # right
    assert vmrd_check.wrong_class_list("R", {"disc", "giraffe"}, VMRD_CLASSES) is None   # mixed
    assert vmrd_check.wrong_class_list("R", {"disc", "apple"}, VMRD_CLASSES) is None     # mixed
    assert vmrd_check.wrong_class_list("R", set(), VMRD_CLASSES) is None


def test_masks_hold_each_object_full_mask_in_xml_order(synthetic_records):
    # Masks/ is written (not read by the package): bit k is the k-th XML object's full mask,
    # so its extent is that object's box, and objects overlap exactly where they are related.
    for rec in synthetic_records:
        packed = cv2.imread(rec.image_path.replace("JPEGImages", "Masks")[:-4] + ".png",
                            cv2.IMREAD_UNCHANGED)
        assert packed.dtype == np.uint16 and packed.shape == (rec.height, rec.width)
        assert int(packed.max()) < 2 ** rec.num_objects
        for k in range(rec.num_objects):
            ys, xs = np.nonzero((packed >> k) & 1)
            np.testing.assert_array_equal([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1],
                                          rec.boxes[k])
            for j in range(k + 1, rec.num_objects):
                both = np.count_nonzero((packed >> k) & (packed >> j) & 1)
                assert (rec.relations[k, j] != NONE) == (both > 0)
    with pytest.raises(ValueError, match="at most 16"):
        S.write_object_masks("/nonexistent/m.png", [np.zeros((2, 2), bool)] * 17)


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
            assert visible >= MIN_VISIBLE_FRACTION * objs[a].area
        with_stack += bool((rel == PARENT).any())
    assert with_stack >= 8


def test_classes(synthetic_root):
    assert SYNTHETIC_CLASSES[0] == "__background__"
    assert len(SYNTHETIC_CLASSES) >= 9 and len(set(SYNTHETIC_CLASSES)) == len(SYNTHETIC_CLASSES)
    assert S.read_manifest(synthetic_root)["classes"] == list(SYNTHETIC_CLASSES)
    with pytest.raises(ValueError):
        S.ensure_dataset("/nonexistent/never", max_objects=10)
