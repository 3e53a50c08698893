"""Prediction JSON reading/validation, the ImagePrediction invariants, and report writing."""

import json

import numpy as np
import pytest

from mtgrasp_jax.atomic import write_json_atomic
from mtgrasp_jax.evaluation.predictions import (
    ImagePrediction,
    PredictionFormatError,
    load_predictions,
    parse_predictions,
    predictions_to_json,
    save_predictions,
)
from mtgrasp_jax.evaluation.report import format_report
from mtgrasp_jax.geometry.grasps import rect_to_corners
from mtgrasp_jax.labels import CHILD, NONE, PARENT

CLASSES = ("__background__", "box", "mobile phone")


def det(box=(0, 0, 10, 10), cls="box", score=0.9, grasp=(1, 1, 9, 1, 9, 5, 1, 5)):
    d = {"box": list(box), "class": cls, "score": score}
    if grasp is not None:
        d["grasp"] = list(grasp)
    return d


def test_parse_valid_and_roundtrip(tmp_path):
    obj = {"img1": {"detections": [det(), det(cls="Mobile Phone ", score=0.5, grasp=None),
                                   det(score=0.2)],
                    "relations": [[0, 1, "parent"], [1, 0, "child"], [2, 1, "none"]]},
           "img2": {"detections": []}}
    p = parse_predictions(obj, CLASSES, image_ids=["img1", "img2", "img3"])
    a = p["img1"]
    np.testing.assert_array_equal(a.classes, [1, 2, 1])
    # grasp corners (1,1) (9,1) (9,5) (1,5): centre (5,3), w 8, h 4, theta 0
    np.testing.assert_allclose(a.grasps[0], [5, 3, 8, 4, 0])
    assert np.all(np.isnan(a.grasps[1]))
    assert a.relations[0, 1] == PARENT and a.relations[1, 0] == CHILD
    assert a.relations[0, 2] == NONE and a.relations[2, 1] == NONE
    assert p["img2"].num_detections == 0
    path = tmp_path / "p.json"
    save_predictions(path, p, CLASSES)
    q = load_predictions(path, CLASSES)
    for k in p:
        for f in ("boxes", "classes", "scores", "relations"):
            np.testing.assert_allclose(getattr(q[k], f), getattr(p[k], f))
        np.testing.assert_allclose(q[k].grasps, p[k].grasps, atol=1e-9)
    assert predictions_to_json(p, CLASSES)["img1"]["relations"] == [[0, 1, "parent"]]


@pytest.mark.parametrize("entry, message", [
    ({"detections": [det(), det(), det(grasp=[1, 2, 3, 4, 5, 6])]},
     "predictions.json: image 000123, detections[2].grasp: expected 8 numbers, got 6"),
    ({"detections": [det(box=[0, 0, 10])]},
     "predictions.json: image 000123, detections[0].box: expected 4 numbers, got 3"),
    ({"detections": [det(box=[5, 0, 1, 10])]}, "detections[0].box: x2 < x1"),
    ({"detections": [det(cls="giraffe")]}, "detections[0].class: unknown class 'giraffe'"),
    ({"detections": [det(cls="__background__")]}, "unknown class"),
    ({"detections": [det(score="high")]}, "detections[0].score[0]: expected a finite number"),
    ({"detections": [{"box": [0, 0, 1, 1], "class": "box"}]}, "detections[0]: missing 'score'"),
    ({"detections": [det(), det()], "relations": [[0, 2, "parent"]]},
     "relations[0]: j = 2 is not a detection index (0..1)"),
    ({"detections": [det(), det()], "relations": [[0, 1, "above"]]},
     "relations[0]: relation 'above'"),
    ({"detections": [det(), det()], "relations": [[0, 0, "parent"]]}, "itself"),
    ({"detections": [det(), det()], "relations": [[0, 1, "parent"], [1, 0, "parent"]]},
     "image 000123, relations[1]: (1, 0) is 'parent' here but 'child' elsewhere"),
    ({"detections": [det()], "relation": []}, "image 000123: unknown key 'relation'"),
    ({"detections": {}}, "image 000123, detections: expected a list"),
    ([], "image 000123: expected an object"),
])
def test_malformed_messages(entry, message):
    with pytest.raises(PredictionFormatError) as e:
        parse_predictions({"000123": entry}, CLASSES, "predictions.json")
    assert message in str(e.value)


def test_unknown_image_and_bad_file(tmp_path):
    with pytest.raises(PredictionFormatError, match="image zz is not in the evaluated split"):
        parse_predictions({"zz": {}}, CLASSES, image_ids=["a"])
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(PredictionFormatError, match="bad.json: not valid JSON"):
        load_predictions(bad, CLASSES)
    with pytest.raises(PredictionFormatError, match="missing.json: cannot read"):
        load_predictions(tmp_path / "missing.json", CLASSES)
    with pytest.raises(PredictionFormatError, match="expected a JSON object"):
        parse_predictions([1], CLASSES)


def test_image_prediction_invariants():
    with pytest.raises(ValueError, match="mirrored"):
        ImagePrediction(np.zeros((2, 4)), [1, 1], [1, 1], np.zeros((2, 5)),
                        [[NONE, PARENT], [NONE, NONE]])
    with pytest.raises(ValueError, match="scores"):
        ImagePrediction(np.zeros((2, 4)), [1, 1], [1], np.zeros((2, 5)), np.full((2, 2), NONE))
    e = ImagePrediction.empty()
    assert e.num_detections == 0 and e.relations.shape == (0, 0)
    p = ImagePrediction.from_pairs(np.zeros((3, 4)), [1, 1, 1], [1, 1, 1], np.zeros((3, 5)),
                                   [(2, 0, CHILD)])
    assert p.relations[0, 2] == PARENT


def test_write_json_atomic_and_report(tmp_path):
    path = tmp_path / "sub" / "m.json"
    write_json_atomic(path, {"a": 1})
    write_json_atomic(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 2}
    assert [f.name for f in path.parent.iterdir()] == ["m.json"]
    with pytest.raises(ValueError):
        write_json_atomic(path, {"a": float("nan")})
    assert json.loads(path.read_text()) == {"a": 2}
    assert [f.name for f in path.parent.iterdir()] == ["m.json"]
    metrics = {"map_with_grasp": 68.0, "det_map_voc07": 90.0, "det_map_all_points": 91.0,
               "obj_recall": 85.7, "obj_precision": 87.2, "image_acc": 66.4,
               "image_acc_by_count": {"2": [61, 65], "3": [130, 209], "4": [55, 106],
                                      "5": [53, 70]},
               "num_images": 450, "per_class": {"box": {"num_gt": 3, "num_det": 4,
                                                        "ap_voc07": 50.0, "ap_all_points": 51.0,
                                                        "ap_with_grasp": None}},
               "protocol": "authors",
               "settings": {"iou_threshold": 0.5, "relation_score_threshold": 0.7}}
    text = format_report(metrics)
    for s in ("Table I", "68.0", "Table II", "85.7", "87.2", "66.4", "61/65", "53/70", "box",
              "score > 0.7", "protocol: authors (the authors' evaluation code"):
        assert s in text
    metrics["protocol"] = "ours"
    assert "protocol: ours (docs/metrics.md" in format_report(metrics)


def test_save_predictions_failure_keeps_old_file(tmp_path, monkeypatch):
    """save_predictions goes through mtgrasp_jax.atomic: a write that fails before the rename
    leaves the previous file whole and no temporary behind."""
    import mtgrasp_jax.atomic

    path = tmp_path / "p.json"
    one = {"a": ImagePrediction.empty()}
    save_predictions(path, one, CLASSES)
    before = path.read_text()
    two = {"a": ImagePrediction.from_pairs([[0, 0, 5, 5]], [1], [0.5], [[2, 2, 3, 1, 0]])}

    def fail(fd):
        raise OSError("disk full")

    monkeypatch.setattr(mtgrasp_jax.atomic.os, "fsync", fail)
    with pytest.raises(OSError, match="disk full"):
        save_predictions(path, two, CLASSES)
    assert path.read_text() == before
    assert [f.name for f in tmp_path.iterdir()] == ["p.json"]
    monkeypatch.undo()
    save_predictions(path, two, CLASSES)
    assert load_predictions(path, CLASSES)["a"].num_detections == 1


def test_grasp_corners_of_5tuple_are_vmrd_order():
    # sanity for the writer: corners of (5, 3, 8, 4, 0) are p1 (1,1) p2 (9,1) p3 (9,5) p4 (1,5)
    np.testing.assert_allclose(rect_to_corners(np.array([5, 3, 8, 4, 0.0])),
                               [[1, 1], [9, 1], [9, 5], [1, 5]])
