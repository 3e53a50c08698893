"""Pictures: draw_scene, draw_relation_graph, and the show command."""

import cv2
import numpy as np
import pytest

import mtgrasp_jax.atomic
from mtgrasp_jax import viz
from mtgrasp_jax.data import vmrd_check
from mtgrasp_jax.labels import CHILD, NONE, PARENT, VMRD_CLASSES


def test_draw_scene_and_graph():
    img = np.full((80, 100, 3), 100, np.uint8)
    boxes = np.array([[5, 5, 50, 50], [30, 30, 90, 70]], np.float32)
    rel = np.array([[NONE, PARENT], [CHILD, NONE]])
    out = viz.draw_scene(img, boxes, [1, 2], VMRD_CLASSES, np.array([[20, 20, 20, 8, 30.0]]),
                         [0], rel, scores=[0.9, 0.5])
    assert out.shape == img.shape and out.dtype == np.uint8 and (out != img).any()
    assert (img == 100).all()  # input untouched
    # The jaw colour appears (jaw edges p2->p3, p4->p1).
    assert (np.abs(out.astype(int) - viz.JAW_COLOUR).sum(-1) < 60).any()
    np.testing.assert_array_equal(viz.relation_levels(rel), [1, 0])
    g = viz.draw_relation_graph(rel, [1, 2], VMRD_CLASSES, size=(120, 160))
    assert g.shape == (120, 160, 3) and g.dtype == np.uint8
    assert viz.hstack([out, g]).shape == (120, 100 + 4 + 160, 3)


def test_save_image_is_atomic(tmp_path, monkeypatch):
    p = tmp_path / "x.png"
    image = np.zeros((4, 5, 3), np.uint8)
    image[..., 0] = 200  # red in RGB: written as BGR, read back by OpenCV as BGR
    viz.save_image(p, image)
    assert cv2.imread(str(p)).shape == (4, 5, 3)
    assert cv2.imread(str(p))[0, 0].tolist() == [0, 0, 200]
    assert [q.name for q in tmp_path.iterdir()] == ["x.png"]
    before = p.read_bytes()

    def fail(fd):
        raise OSError("disk full")

    monkeypatch.setattr(mtgrasp_jax.atomic.os, "fsync", fail)
    with pytest.raises(OSError, match="disk full"):
        viz.save_image(p, np.full((6, 7, 3), 255, np.uint8))
    assert p.read_bytes() == before  # the old picture, whole
    assert [q.name for q in tmp_path.iterdir()] == ["x.png"]
    monkeypatch.undo()
    q = tmp_path / "noext"  # no extension: PNG
    viz.save_image(q, np.zeros((3, 2, 3), np.uint8))
    assert q.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    viz.save_image(tmp_path / "y.jpg", np.zeros((8, 8, 3), np.uint8))
    assert (tmp_path / "y.jpg").read_bytes()[:2] == b"\xff\xd8"


def test_show_command(synthetic_root, tmp_path):
    out = tmp_path / "show.png"
    assert vmrd_check.main(["show", str(synthetic_root), "--id", "000001", "--out", str(out)]) == 0
    assert cv2.imread(str(out)) is not None
    out2 = tmp_path / "aug.png"
    assert vmrd_check.main(["show", str(synthetic_root), "--id", "000001", "--split", "trainval",
                      "--augment", "3", "--out", str(out2)]) == 0
    assert cv2.imread(str(out2)) is not None
    assert vmrd_check.main(["show", str(synthetic_root), "--id", "000001", "--split", "test",
                      "--out", str(tmp_path / "no.png")]) == 1
