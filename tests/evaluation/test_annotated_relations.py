"""The one-sided relation ground truth read again from the annotations, and
``evaluate.py --protocol`` end to end on a tree whose relation is written on one side only."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from vmrd_tree import grasp_corners, write_scene_tree

from mtgrasp_jax.data.vmrd import VMRDReader
from mtgrasp_jax.evaluation.annotated_relations import (
    AnnotationMismatch,
    annotation_path,
    one_sided_relations,
    read_one_sided,
)
from mtgrasp_jax.labels import CHILD, NONE, PARENT

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import evaluate  # noqa: E402

# 000001: "box" (node 5) under "mobile phone" (node 7), written on the phone's side only (its
# <father> lists 5; the box's <children> is empty). 000002: three objects, nodes 3, 1, 2 in file
# order; node 1 lies on node 3 (written on both sides) and node 2 lies on node 1 (written on
# node 1's side only: its <children> lists 2).
SCENES = {
    "000001": [("box", 5, (10, 10, 60, 60), [], []),
               ("mobile phone", 7, (40, 20, 90, 50), [5], [])],
    "000002": [("apple", 3, (0, 0, 30, 30), [], [1]),
               ("banana", 1, (40, 0, 70, 30), [3], [2]),
               ("cup", 2, (80, 0, 110, 30), [], [])],
}


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return write_scene_tree(tmp_path_factory.mktemp("vmrd"), SCENES,
                            {"test": ["000001", "000002"]})


def test_one_sided_matrix_read_from_the_annotation(tree):
    recs = VMRDReader(tree).read_split("test")
    r1, r2 = recs
    assert annotation_path(r1) == tree / "Annotations" / "000001.xml"
    # 000001: (box, phone) from the box's lists: nothing -> NONE; (phone, box): father 5 ->
    # CHILD. The record's own matrix is mirrored: (box, phone) PARENT.
    np.testing.assert_array_equal(one_sided_relations(r1), [[NONE, NONE], [CHILD, NONE]])
    np.testing.assert_array_equal(r1.relations, [[NONE, PARENT], [CHILD, NONE]])
    # 000002 (objects in file order: node 3, node 1, node 2):
    #   row node 3: children [1] -> (3, 1) PARENT; node 2 not listed -> NONE.
    #   row node 1: father [3] -> (1, 3) CHILD; children [2] -> (1, 2) PARENT.
    #   row node 2: lists nothing -> NONE, NONE (the mirrored record has (2, 1) CHILD).
    np.testing.assert_array_equal(one_sided_relations(r2), [[NONE, PARENT, NONE],
                                                            [CHILD, NONE, PARENT],
                                                            [NONE, NONE, NONE]])
    assert r2.relations[2, 1] == CHILD
    assert set(read_one_sided(recs)) == {"000001", "000002"}


def test_annotation_changed_or_unreadable(tree, tmp_path):
    root = write_scene_tree(tmp_path / "t", SCENES, {"test": ["000001"]})
    rec = VMRDReader(root).read_split("test")[0]
    xml = root / "Annotations" / "000001.xml"
    xml.write_text(xml.read_text().replace("<index>7</index>", "<index>8</index>"))
    with pytest.raises(AnnotationMismatch, match=r"000001.xml: its objects \(node ids \[5, 8\]"):
        one_sided_relations(rec)
    xml.write_text(xml.read_text().replace("<index>8</index>", "<index>7.0</index>"))
    np.testing.assert_array_equal(one_sided_relations(rec), [[NONE, NONE], [CHILD, NONE]])
    xml.write_text("<annotation>")
    with pytest.raises(AnnotationMismatch, match="cannot read the annotation again"):
        one_sided_relations(rec)


def perfect():
    """Right detections of both images, relations right (the mirrored GT's)."""
    out = {}
    for image_id, objs in SCENES.items():
        dets = [{"box": list(box), "class": name, "score": 0.9 - 0.1 * k,
                 "grasp": grasp_corners(box)} for k, (name, _, box, _, _) in enumerate(objs)]
        out[image_id] = {"detections": dets}
    out["000001"]["relations"] = [[0, 1, "parent"]]
    out["000002"]["relations"] = [[0, 1, "parent"], [1, 2, "parent"]]
    return out


def test_cli_protocols_on_one_sided_relations(tree, tmp_path, capsys):
    pred = tmp_path / "p.json"
    pred.write_text(json.dumps(perfect()))
    m = {}
    for protocol in ("ours", "authors"):
        out = tmp_path / f"{protocol}.json"
        assert evaluate.main(["--predictions", str(pred), "--data-root", str(tree),
                              "--protocol", protocol, "--out", str(out)]) == 0
        m[protocol] = json.loads(out.read_text())
        assert f"protocol: {protocol}" in capsys.readouterr().out
    assert m["ours"]["protocol"] == "ours" and m["authors"]["protocol"] == "authors"
    # ours: every pair right: 1 + 3 TP of 4 pairs, both images accurate.
    assert (m["ours"]["rel_tp"], m["ours"]["rel_fp"], m["ours"]["image_acc"]) == (4, 0, 100.0)
    # authors (VMRD class ids: box 1, mobile phone 8; apple 6, banana 2, cup 18):
    #   000001: box first; (box, phone) read from the box's lists: NONE; predicted PARENT -> FP.
    #   000002: order banana (2), apple (6), cup (18): (banana, apple) banana's father 3 ->
    #   CHILD, predicted CHILD -> TP; (banana, cup) banana's children 2 -> PARENT = predicted
    #   -> TP; (apple, cup): NONE = predicted -> TP.  -> tp 3, fp 1, Image Acc. 50.
    a = m["authors"]
    assert (a["rel_tp"], a["rel_fp"], a["rel_num_gt_pairs"], a["image_acc"]) == (3, 1, 4, 50.0)
    assert a["obj_recall"] == pytest.approx(75.0) and a["obj_precision"] == pytest.approx(75.0)
    # exact boxes: both mAPs 100 in both protocols (5 classes with GT, each detected right)
    for q in m.values():
        for key in ("det_map_voc07", "det_map_all_points", "map_with_grasp"):
            assert q[key] == pytest.approx(100.0), key
    # --reference-gt-counting is gone (replaced by --protocol authors)
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--predictions", str(pred), "--data-root", str(tree),
                       "--reference-gt-counting"])
    assert e.value.code == 2


def test_ckpt_protocol_authors_matches_its_saved_predictions(tiny, tiny_workdir, tmp_path,
                                                              capsys):
    """--ckpt --protocol authors records the protocol, and scoring the predictions it saved
    with --predictions --protocol authors gives the same figures (the one-sided relations read
    from the synthetic scenes' annotations in both)."""
    import shutil

    shutil.copytree(tiny_workdir, tmp_path / "w")
    assert evaluate.main(["--ckpt", str(tmp_path / "w"), "--pictures", "0", "--protocol",
                          "authors"]) == 0
    printed = capsys.readouterr().out
    assert "protocol: authors" in printed
    folder = tmp_path / "w" / "eval_authors"   # its own folder: DIR/eval is ours' default
    assert f"wrote {folder}: metrics.json, predictions.json and 0 pictures" in printed
    assert not (tmp_path / "w" / "eval").exists()
    m = json.loads((folder / "metrics.json").read_text())
    assert m["protocol"] == "authors"
    preds = folder / "predictions.json"
    for protocol in ("authors", "ours"):
        out = tmp_path / f"{protocol}.json"
        assert evaluate.main(["--predictions", str(preds), "--data-root", tiny.data.root,
                              "--protocol", protocol, "--out", str(out)]) == 0
        m2 = json.loads(out.read_text())
        assert m2["protocol"] == protocol
        if protocol == "authors":
            for key in ("det_map_voc07", "det_map_all_points", "map_with_grasp", "obj_recall",
                        "obj_precision", "image_acc", "rel_tp", "rel_fp"):
                assert m2[key] == pytest.approx(m[key], abs=1e-9), key
