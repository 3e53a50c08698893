"""The VMRD writer: what it writes, the reader (``data/vmrd.py``) reads back (boxes, classes,
node ids, grasps, relations), and the built-in synthetic scenes' files stay as they were."""

import hashlib
import math

import numpy as np
import pytest

from mtgrasp_jax.data import vmrd_writer
from mtgrasp_jax.data.vmrd import VMRDReader
from mtgrasp_jax.geometry.grasps import corners_to_rect, rect_to_corners
from mtgrasp_jax.labels import CHILD, NONE, PARENT, SYNTHETIC_CLASSES


def _random_scene(rng, n, h, w, whole):
    """A random scene of ``n`` objects: boxes with whole-pixel corners (``whole``) or not,
    node ids that are not the index order, a random stacking (a DAG), 0-4 grasps each."""
    x1 = rng.uniform(0, w - 30, n)
    y1 = rng.uniform(0, h - 30, n)
    boxes = np.stack([x1, y1, x1 + rng.uniform(0.3, 29, n), y1 + rng.uniform(0.3, 29, n)], -1)
    if whole:
        boxes = np.floor(boxes)
        boxes[:, 2:] = np.maximum(boxes[:, 2:], boxes[:, :2] + 1)
    rel = np.full((n, n), NONE, np.int32)
    for i in range(n):
        for j in range(i):
            if rng.uniform() < 0.4:          # i lies on j: i is j's child
                rel[i, j], rel[j, i] = CHILD, PARENT
    grasps = [np.concatenate([rng.uniform(10, min(h, w) - 10, (g, 2)),
                              rng.uniform(8, 40, (g, 2)), rng.uniform(-85, 85, (g, 1))], -1)
              for g in rng.integers(0, 5, n)]
    return vmrd_writer.SceneAnnotation(
        names=[SYNTHETIC_CLASSES[int(c)] for c in rng.integers(1, len(SYNTHETIC_CLASSES), n)],
        boxes=boxes, node_ids=[int(v) for v in rng.choice(np.arange(1, 4 * n), n, False)],
        relations=rel, grasps=grasps, order=rng.permutation(n))


@pytest.mark.parametrize("whole", [True, False])
def test_write_then_read_gives_back_boxes_grasps_and_relations(tmp_path, whole):
    rng = np.random.default_rng(3 + whole)
    h, w = 90, 120
    vmrd_writer.make_layout(tmp_path)
    scenes = {}
    for k in range(6):
        scene = _random_scene(rng, int(rng.integers(1, 7)), h, w, whole)
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        vmrd_writer.write_scene(tmp_path, f"{k:03d}", image, scene, folder="test")
        scenes[f"{k:03d}"] = scene
    vmrd_writer.write_split(tmp_path, "trainval", list(scenes))
    reader = VMRDReader(tmp_path, classes=SYNTHETIC_CLASSES)
    records = reader.read_split("trainval")
    assert [r.image_id for r in records] == list(scenes) and reader.problems == []
    for rec in records:
        scene = scenes[rec.image_id]
        assert (rec.height, rec.width) == (h, w)
        # the reader's objects are in file order: ``order``
        order = list(scene.order)
        np.testing.assert_array_equal(rec.node_ids, np.asarray(scene.node_ids)[order])
        names = [SYNTHETIC_CLASSES[c] for c in rec.classes]
        assert names == [scene.names[i] for i in order]
        # boxes: the smallest whole-pixel box holding each; exactly the box when it is one
        b = scene.boxes[order]
        np.testing.assert_array_equal(rec.boxes, np.concatenate([np.floor(b[:, :2]),
                                                                 np.ceil(b[:, 2:])], -1))
        if whole:
            np.testing.assert_array_equal(rec.boxes, b.astype(np.float32))
        assert np.all(rec.boxes[:, :2] <= b[:, :2]) and np.all(rec.boxes[:, 2:] >= b[:, 2:])
        # relations, mirrored by the reader, are the scene's in file order
        np.testing.assert_array_equal(rec.relations, scene.relations[np.ix_(order, order)])
        # grasps: file order, each owned by its object, the rectangle to the corners' rounding
        want = [(r, g) for r, i in enumerate(order) for g in scene.grasps[i]]
        assert len(rec.grasps) == len(want)
        np.testing.assert_array_equal(rec.grasp_owner, [r for r, _ in want])
        for got, (_, g) in zip(rec.grasps, want, strict=True):
            written = np.array([float(f"{v:.1f}") for v in rect_to_corners(g).reshape(-1)])
            np.testing.assert_array_equal(got, corners_to_rect(written).astype(np.float32))
            # each corner coordinate moves by at most 0.05: the centre by 0.05, w and h by
            # at most the distance the two ends of a side move apart, 2 * 0.05 * sqrt(2)
            np.testing.assert_allclose(got[:2], g[:2], atol=0.05 + 1e-5)
            np.testing.assert_allclose(got[2:4], g[2:4], atol=0.1 * math.sqrt(2) + 1e-5)
            assert abs(got[4] - g[4]) < 0.5          # degrees; w, h >= 8 px


def test_bndbox_is_outward_whole_pixels_and_refuses_empty_boxes():
    assert vmrd_writer.bndbox((0.0, 1.0, 20.0, 31.0)) == (1, 2, 21, 32)   # int(x) + 1
    assert vmrd_writer.bndbox((2.6, 3.2, 20.0001, 3.4)) == (3, 4, 22, 5)
    for bad in ((5, 5, 5, 9), (5, 5, 9, 4), (0, 0, math.inf, 3), (math.nan, 0, 3, 3)):
        with pytest.raises(ValueError, match="empty or not finite"):
            vmrd_writer.bndbox(bad)


def test_order_must_be_a_permutation(tmp_path):
    scene = vmrd_writer.SceneAnnotation(names=["disc", "bar"], boxes=np.ones((2, 4)) * [0, 0, 4, 4],
                                        node_ids=[1, 2], relations=np.full((2, 2), NONE),
                                        grasps=[np.zeros((0, 5))] * 2, order=[1, 1])
    with pytest.raises(ValueError, match="not a permutation"):
        vmrd_writer.annotation_xml("a", (8, 8), scene, "test")


# SHA-256 of the text files (XML, grasps, splits) of ``synthetic_root`` (12 + 4 images, 128 px),
# as data/synthetic.py wrote them before the writer was its own module; the JPEG and PNG bytes
# are left out (they are the image codec's).
SYNTHETIC_TEXT_SHA256 = "99180289c1553d90cf751d497b384cd697df2d7e253209b4754dab04d66c1682"


def test_the_built_in_scenes_text_files_are_unchanged(synthetic_root):
    h = hashlib.sha256()
    paths = [*sorted(synthetic_root.glob("Grasps/*.txt")),
             *sorted(synthetic_root.glob("Annotations/*.xml")),
             *sorted(synthetic_root.glob("ImageSets/Main/*.txt"))]
    assert len(paths) == 16 + 16 + 2
    for p in paths:
        h.update(str(p.relative_to(synthetic_root)).encode())
        h.update(p.read_bytes())
    assert h.hexdigest() == SYNTHETIC_TEXT_SHA256
