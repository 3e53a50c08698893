"""The VMRD reader on hand-written files: exact arrays, every bad input, the check command."""

import io
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from mtgrasp_jax.data import vmrd
from mtgrasp_jax.data.jpeg import jpeg_size
from mtgrasp_jax.data.vmrd import VMRDFormatError, VMRDReader
from mtgrasp_jax.labels import CHILD, NONE, PARENT

# A hand-written image "a": 150 x 200 (H x W). Objects in FILE order; node ids are not the file
# order; boxes are 1-based in the XML; relations are partly one-sided (node 7 lists child 3,
# node 3 does not list father 7; nodes 3 and 12 list each other).
XML_A = """<annotation>
  <filename>a.jpg</filename>
  <size><width>999</width><height>999</height><depth>3</depth></size>
  <object>
    <name> Apple </name>
    <difficult>0</difficult>
    <bndbox><xmin>11</xmin><ymin>21</ymin><xmax>51</xmax><ymax>61</ymax></bndbox>
    <index>7</index>
    <father></father>
    <children><num>3</num></children>
  </object>
  <object>
    <name>mobile phone</name>
    <bndbox><xmin>31</xmin><ymin>41</ymin><xmax>101.5</xmax><ymax>81</ymax></bndbox>
    <index>3</index>
    <father/>
    <children><num>12</num></children>
  </object>
  <object>
    <name>Box</name>
    <bndbox><xmin>1</xmin><ymin>1</ymin><xmax>201</xmax><ymax>151</ymax></bndbox>
    <index>12</index>
    <father><num>3</num></father>
    <children></children>
  </object>
</annotation>
"""

GRASPS_A = """10 20 30 20 30 30 10 30 3

50 50 50 70 40 70 40 50 7 1 extra
0.0 0.0 10.0 -10.0 20.0 0.0 10.0 10.0 12 x
"""

# A second, simple image "b": one bar-like object, node 1.
XML_B = """<annotation>
  <object><name>pen</name>
    <bndbox><xmin>5</xmin><ymin>5</ymin><xmax>40</xmax><ymax>20</ymax></bndbox>
    <index>1</index><father></father><children></children></object>
</annotation>
"""
GRASPS_B = "10 5 10 20 14 20 14 5 1\n"


def write_image(path, h, w, value=128):
    img = np.full((h, w, 3), value, np.uint8)
    assert cv2.imwrite(str(path), img)


def write_tree(root: Path, scenes=None, splits=None) -> Path:
    """Write a VMRD-layout tree. scenes: {id: (xml, grasps, (h, w))}."""
    scenes = scenes or {"a": (XML_A, GRASPS_A, (150, 200)), "b": (XML_B, GRASPS_B, (60, 80))}
    splits = splits or {"trainval": list(scenes), "test": ["b"]}
    for sub in ("Annotations", "JPEGImages", "Grasps", "ImageSets/Main"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for image_id, (xml, grasps, (h, w)) in scenes.items():
        (root / "Annotations" / f"{image_id}.xml").write_text(xml)
        (root / "Grasps" / f"{image_id}.txt").write_text(grasps)
        write_image(root / "JPEGImages" / f"{image_id}.jpg", h, w)
    for split, ids in splits.items():
        (root / "ImageSets" / "Main" / f"{split}.txt").write_text("".join(f"{i}\n" for i in ids))
    return root


@pytest.fixture()
def vmrd_tree(tmp_path):
    return write_tree(tmp_path / "vmrd")



def test_reads_exact_arrays(vmrd_tree):
    reader = VMRDReader(vmrd_tree)
    recs = reader.read_split("trainval")
    assert [r.image_id for r in recs] == ["a", "b"]
    a = recs[0]
    assert (a.height, a.width) == (150, 200)  # from the image, not the XML <size>
    assert a.image_path.endswith("JPEGImages/a.jpg")
    np.testing.assert_array_equal(a.boxes, np.array(
        [[10, 20, 50, 60], [30, 40, 100.5, 80], [0, 0, 200, 150]], np.float32))
    assert a.boxes.dtype == np.float32
    # apple = 6, mobile phone = 8, box = 1 (labels.VMRD_CLASSES)
    np.testing.assert_array_equal(a.classes, [6, 8, 1])
    np.testing.assert_array_equal(a.node_ids, [7, 3, 12])
    assert a.classes.dtype == np.int32 and a.node_ids.dtype == np.int32
    # node 7 (obj 0) has child 3 (obj 1); node 3 (obj 1) does not list its father: derived.
    # node 3 (obj 1) has child 12 (obj 2), and node 12 lists father 3: consistent.
    expected = np.array([[NONE, PARENT, NONE],
                         [CHILD, NONE, PARENT],
                         [NONE, CHILD, NONE]])
    np.testing.assert_array_equal(a.relations, expected)
    assert a.relations.dtype == np.int32
    # Grasps: blank line skipped, extra tokens ignored, owners by node id.
    np.testing.assert_allclose(a.grasps, np.array([
        [20, 25, 20, 10, 0],
        [45, 60, 20, 10, 90],
        [10, 0, np.sqrt(200), np.sqrt(200), -45],
    ]), atol=1e-4)
    assert a.grasps.dtype == np.float32
    np.testing.assert_array_equal(a.grasp_owner, [1, 0, 2])
    assert a.grasp_owner.dtype == np.int32
    assert recs[1].num_objects == 1 and recs[1].classes[0] == 10  # pen
    assert reader.problems == [] and reader.skipped == 0
    assert [r.image_id for r in reader.read_split("test")] == ["b"]
    img = a.load_image()
    assert img.shape == (150, 200, 3) and img.dtype == np.uint8


def _mutate(root, image_id="a", xml=None, grasps=None, image_bytes=None, remove=None):
    if xml is not None:
        (root / "Annotations" / f"{image_id}.xml").write_text(xml)
    if grasps is not None:
        (root / "Grasps" / f"{image_id}.txt").write_text(grasps)
    if image_bytes is not None:
        (root / "JPEGImages" / f"{image_id}.jpg").write_bytes(image_bytes)
    if remove is not None:
        (root / remove).unlink()


BAD_CASES = {
    "unknown_class": (dict(xml=XML_A.replace("Box", "spaceship")),
                      r"Annotations/a\.xml: object 2: unknown class 'spaceship'"),
    "grasp_missing_node": (dict(grasps=GRASPS_A.replace(" 7 1 extra", " 99 1 extra")),
                           r"Grasps/a\.txt:3: grasp names missing node 99"),
    "relation_missing_node": (dict(xml=XML_A.replace("<num>12</num>", "<num>42</num>")),
                              r"Annotations/a\.xml: object 1 \(node 3\): <children> names "
                              r"missing node 42"),
    "zero_area_box": (dict(xml=XML_A.replace("<xmax>51</xmax>", "<xmax>11</xmax>")),
                      r"Annotations/a\.xml: object 0: zero-area box"),
    "unreadable_image": (dict(image_bytes=b"this is not a jpeg"),
                         r"JPEGImages/a\.jpg: unreadable image"),
    "missing_grasp_file": (dict(remove="Grasps/a.txt"), r"Grasps/a\.txt: missing file"),
    "missing_image_file": (dict(remove="JPEGImages/a.jpg"), r"JPEGImages/a\.jpg: missing file"),
    "malformed_box_number": (dict(xml=XML_A.replace("<ymin>21</ymin>", "<ymin>2x1</ymin>")),
                             r"Annotations/a\.xml: object 0: malformed number '2x1'"),
    "malformed_grasp_number": (dict(grasps=GRASPS_A.replace("30 30 10 30 3", "30 3.0.0 10 30 3")),
                               r"Grasps/a\.txt:1: malformed number"),
    "malformed_node_id": (dict(grasps=GRASPS_A.replace("10 30 3\n", "10 30 three\n")),
                          r"Grasps/a\.txt:1: malformed grasp node id 'three'"),
    "short_grasp_line": (dict(grasps=GRASPS_A + "1 2 3 4\n"),
                         r"Grasps/a\.txt:5: grasp line has 4 tokens"),
    "degenerate_grasp": (dict(grasps=GRASPS_A + "5 5 5 5 5 5 5 5 3\n"),
                         r"Grasps/a\.txt:5: degenerate grasp"),
    "no_objects": (dict(xml="<annotation><filename>a.jpg</filename></annotation>"),
                   r"Annotations/a\.xml: image has no objects"),
    "malformed_xml": (dict(xml="<annotation><object>"), r"Annotations/a\.xml: malformed XML"),
    "contradicting_sides": (dict(xml=XML_A.replace("<father><num>3</num></father>",
                                                   "<children><num>3</num></children>", 1)
                                 .replace("<children></children>\n  </object>\n</annotation>",
                                          "\n  </object>\n</annotation>")),
                            r"Annotations/a\.xml: relation of nodes 3 and 12 contradicts"),
    "duplicate_index": (dict(xml=XML_A.replace("<index>12</index>", "<index>7</index>")),
                        r"Annotations/a\.xml: object 2: duplicate node id 7"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_strict_raises_naming_the_file(vmrd_tree, case):
    kwargs, pattern = BAD_CASES[case]
    _mutate(vmrd_tree, **kwargs)
    with pytest.raises(VMRDFormatError, match=pattern) as e:
        VMRDReader(vmrd_tree).read_split("trainval")
    assert isinstance(e.value, ValueError)
    assert str(vmrd_tree) in str(e.value)


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_lenient_skips_and_check_reports(vmrd_tree, case, caplog):
    kwargs, pattern = BAD_CASES[case]
    _mutate(vmrd_tree, **kwargs)
    reader = VMRDReader(vmrd_tree, strict=False)
    recs = reader.read_split("trainval")
    assert [r.image_id for r in recs] == ["b"]
    assert reader.skipped == 1
    assert any(re.search(pattern, p) for p in reader.problems), reader.problems
    assert sum("skipping image a" in r.getMessage() for r in caplog.records) == 1
    out = io.StringIO()
    assert vmrd.check(vmrd_tree, out=out) >= 1
    assert re.search(pattern, out.getvalue())
    assert vmrd.main(["check", str(vmrd_tree)]) == 1


def test_id_without_files(vmrd_tree):
    (vmrd_tree / "ImageSets/Main/trainval.txt").write_text("a\nghost\nb\n")
    with pytest.raises(VMRDFormatError, match=r"Annotations/ghost\.xml: missing file \(id "
                                              r"'ghost' is listed in ImageSets"):
        VMRDReader(vmrd_tree).read_split("trainval")
    reader = VMRDReader(vmrd_tree, strict=False)
    assert len(reader.read_split("trainval")) == 2 and reader.skipped == 1


def test_missing_split_file(vmrd_tree):
    with pytest.raises(VMRDFormatError, match=r"ImageSets/Main/val\.txt: missing file"):
        VMRDReader(vmrd_tree).read_split("val")


def test_check_with_the_synthetic_list_names_the_vmrd_list(vmrd_tree, capsys, caplog):
    assert vmrd.default_class_list(vmrd_tree) == "vmrd"   # no synthetic manifest
    assert vmrd.main(["check", str(vmrd_tree), "--classes", "synthetic"]) == 1
    captured = capsys.readouterr()
    assert captured.out.splitlines()[-1] == (
        f"every class in {vmrd_tree} is a VMRD class: use --classes vmrd")
    assert "unknown class" not in captured.out + captured.err
    assert not caplog.records        # check lists problems itself: no warning per image


def test_check_lists_unknown_classes_that_fit_no_list(vmrd_tree, capsys):
    xml = vmrd_tree / "Annotations" / "b.xml"
    xml.write_text(xml.read_text().replace("<name>pen</name>", "<name>giraffe</name>"))
    assert vmrd.main(["check", str(vmrd_tree)]) == 1
    out = capsys.readouterr().out
    assert "problems: 2\n" in out and out.count("unknown class 'giraffe'") == 2  # b: 2 splits
    assert "--classes" not in out


def test_check_clean_tree(vmrd_tree, capsys):
    assert vmrd.main(["check", str(vmrd_tree)]) == 0
    out = capsys.readouterr().out
    assert "split trainval: 2 images (0 skipped), 4 objects, 4 grasps, 2 parent-child pairs" in out
    assert "split test: 1 images" in out
    assert "objects per image: 1: 2, 3: 1" in out
    assert "apple: 1" in out and "pen: 2" in out
    assert "problems: 0" in out


def test_png_named_jpg_falls_back_to_opencv(vmrd_tree):
    import cv2

    p = vmrd_tree / "JPEGImages" / "b.jpg"
    ok, buf = cv2.imencode(".png", np.zeros((33, 44, 3), np.uint8))
    p.write_bytes(buf.tobytes())
    rec = VMRDReader(vmrd_tree).read_record("b")
    assert (rec.height, rec.width) == (33, 44)


def test_jpeg_size_reads_header(tmp_path):
    p = tmp_path / "x.jpg"
    write_image(p, 37, 91)
    assert jpeg_size(p) == (37, 91)
