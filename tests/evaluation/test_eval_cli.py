"""evaluate.py end to end on a tiny VMRD tree written here (docs/data.md layout)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from vmrd_tree import grasp_corners, write_scene_tree

from mtgrasp_jax.data import vmrd

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


import evaluate  # noqa: E402

# Image 000001: "box" (node 5, 0-based box 10 10 60 60) under "mobile phone" (node 7, 40 20 90 50,
# lies on the box). Image 000002: one "apple" (node 1). Image 000003 is in trainval only.
SCENES = {
    "000001": [("box", 5, (10, 10, 60, 60), [], [7]), ("mobile phone", 7, (40, 20, 90, 50), [5],
                                                      [])],
    "000002": [("apple", 1, (20, 20, 50, 50), [], [])],
    "000003": [("apple", 1, (20, 20, 50, 50), [], [])],
}


def write_tree(root: Path):
    write_scene_tree(root, SCENES, {"test": ["000001", "000002"], "trainval": ["000003"]})


def perfect_predictions():
    dets = [{"box": list(box), "class": name, "score": 0.9 - 0.1 * k,
             "grasp": grasp_corners(box)}
            for k, (name, _, box, _, _) in enumerate(SCENES["000001"])]
    # detection 0 (box) is the parent of detection 1 (the phone lies on it)
    return {"000001": {"detections": dets, "relations": [[0, 1, "parent"]]}}


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("vmrd")
    write_tree(root)
    return root


def test_cli_scores_and_writes_metrics(tree, tmp_path, capsys):
    pred = tmp_path / "preds.json"
    pred.write_text(json.dumps(perfect_predictions()))
    rc = evaluate.main(["--predictions", str(pred), "--data-root", str(tree)])
    out = capsys.readouterr().out
    assert rc == 0
    m = json.loads((tmp_path / "preds_metrics.json").read_text())  # beside the predictions
    assert f"wrote {tmp_path / 'preds_metrics.json'}" in out
    # classes with GT in the test split: box, mobile phone (both perfect: AP 100), apple (image
    # 000002 absent from the file = no detections: AP 0) -> means 200 / 3.
    assert m["num_images"] == 2
    for key in ("det_map_voc07", "det_map_all_points", "map_with_grasp"):
        assert m[key] == pytest.approx(200 / 3), key
    assert m["per_class"]["apple"]["ap_with_grasp"] == 0.0
    # relations: 000001 tp 1 of 1 GT pair; 000002 one GT object, no pairs -> both accurate.
    assert (m["obj_recall"], m["obj_precision"], m["image_acc"]) == (100.0, 100.0, 100.0)
    assert m["image_acc_by_count"]["1"] == [1, 1] and m["image_acc_by_count"]["2"] == [1, 1]
    assert "Table I" in out and "Table II" in out and "66.7" in out

    # A wrong relation direction: the pair becomes FP, image 000001 inaccurate.
    wrong = perfect_predictions()
    wrong["000001"]["relations"] = [[1, 0, "parent"]]
    pred.write_text(json.dumps(wrong))
    out_path = tmp_path / "other" / "m2.json"
    assert evaluate.main(["--predictions", str(pred), "--data-root", str(tree),
                          "--out", str(out_path)]) == 0
    m2 = json.loads(out_path.read_text())
    assert (m2["rel_tp"], m2["rel_fp"], m2["image_acc"]) == (0, 1, 50.0)


def test_cli_malformed_input_exit_code(tree, tmp_path):
    bad = perfect_predictions()
    bad["000001"]["detections"][0]["grasp"] = [1, 2, 3, 4, 5, 6]
    pred = tmp_path / "predictions.json"
    pred.write_text(json.dumps(bad))
    proc = subprocess.run(
        [sys.executable, str(REPO / "evaluate.py"), "--predictions", str(pred),
         "--data-root", str(tree), "--split", "test"],
        capture_output=True, text=True, cwd=tmp_path, timeout=120,
        env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 2, proc.stderr
    assert ("predictions.json: image 000001, detections[0].grasp: expected 8 numbers, got 6"
            in proc.stderr)
    assert sorted(tmp_path.iterdir()) == [pred]   # no metrics file written


def test_cli_rejects_image_of_other_split(tree, tmp_path, capsys):
    p = perfect_predictions()
    p["000003"] = {"detections": []}
    pred = tmp_path / "p.json"
    pred.write_text(json.dumps(p))
    assert evaluate.main(["--predictions", str(pred), "--data-root", str(tree)]) == 2
    assert "image 000003 is not in the evaluated split" in capsys.readouterr().err
    # and the same ids are fine on the split they belong to
    pred.write_text(json.dumps({"000003": {"detections": []}}))
    assert evaluate.main(["--predictions", str(pred), "--data-root", str(tree),
                          "--split", "trainval"]) == 0


def test_cli_bad_data_root(tmp_path, capsys):
    pred = tmp_path / "p.json"
    pred.write_text("{}")
    assert evaluate.main(["--predictions", str(pred), "--data-root",
                          str(tmp_path / "nowhere")]) == 2
    assert "error:" in capsys.readouterr().err


def test_cli_synthetic_scenes_perfect_predictions(tmp_path, capsys):
    """Perfect predictions built from the reader's own records, saved with save_predictions,
    scored through the CLI on the built-in synthetic scenes: every metric is 100."""
    from mtgrasp_jax.data import synthetic
    from mtgrasp_jax.evaluation import ImagePrediction, save_predictions
    from mtgrasp_jax.labels import SYNTHETIC_CLASSES

    root = synthetic.ensure_dataset(tmp_path / "syn", num_train=1, num_test=4,
                                    image_size=(160, 160), workers=1)
    classes = SYNTHETIC_CLASSES
    recs = vmrd.VMRDReader(root, classes=classes).read_split("test")
    preds = {}
    for r in recs:
        first = [int(np.nonzero(r.grasp_owner == k)[0][0]) for k in range(r.num_objects)]
        preds[r.image_id] = ImagePrediction(r.boxes, r.classes, np.full(r.num_objects, 0.9),
                                            r.grasps[first], r.relations)
    path = tmp_path / "preds.json"
    save_predictions(path, preds, classes)
    # no --classes: the built-in scenes (their manifest at the root) get the synthetic list
    assert evaluate.main(["--predictions", str(path), "--data-root", str(root)]) == 0
    m = json.loads((tmp_path / "preds_metrics.json").read_text())
    for key in ("det_map_voc07", "det_map_all_points", "map_with_grasp", "obj_recall",
                "obj_precision", "image_acc"):
        assert m[key] == pytest.approx(100.0), key
    assert m["num_images"] == 4
    assert m["classes"] == "synthetic"
    assert set(m["per_class"]) == set(classes[1:])
    # an explicit --classes wins: the VMRD list does not know the synthetic classes
    capsys.readouterr()
    assert evaluate.main(["--predictions", str(path), "--data-root", str(root),
                          "--classes", "vmrd", "--out", str(tmp_path / "vmrd.json")]) == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "vmrd.json").exists()


def test_class_list_for_root(tree, tmp_path):
    from mtgrasp_jax.data.synthetic import GENERATOR, MANIFEST
    from mtgrasp_jax.evaluation.scoring import class_list_for_root
    from mtgrasp_jax.labels import class_list_by_name

    assert class_list_for_root(tree) == ("vmrd", class_list_by_name("vmrd"))
    assert class_list_for_root(tree, "synthetic") == ("synthetic",
                                                      class_list_by_name("synthetic"))
    (tmp_path / MANIFEST).write_text('{"seed": 0}')   # not this generator's manifest
    assert class_list_for_root(tmp_path)[0] == "vmrd"
    (tmp_path / MANIFEST).write_text(json.dumps({"generator": GENERATOR, "seed": 0}))
    assert class_list_for_root(tmp_path)[0] == "synthetic"
    assert class_list_for_root(tmp_path, "vmrd")[0] == "vmrd"


def test_scored_predictions_never_replace_another_evaluations_metrics(tree, tmp_path, capsys):
    """Default names per protocol and split beside the predictions; the same evaluation again
    replaces its own file; another data root, an explicit --out onto another evaluation's
    metrics, onto the predictions or onto a file of the user's is refused and changes nothing."""
    pred = tmp_path / "preds.json"
    pred.write_text(json.dumps(perfect_predictions()))
    base = ["--predictions", str(pred), "--data-root", str(tree)]
    assert evaluate.main(base) == 0
    assert evaluate.main([*base, "--protocol", "authors"]) == 0
    assert evaluate.main([*base, "--relation-score-threshold", "0.3"]) == 0
    ours, authors = tmp_path / "preds_metrics.json", tmp_path / "preds_metrics_authors.json"
    low = tmp_path / "preds_metrics_rel0.3.json"
    assert json.loads(ours.read_text())["protocol"] == "ours"
    assert json.loads(authors.read_text())["protocol"] == "authors"
    assert json.loads(low.read_text())["settings"]["relation_score_threshold"] == 0.3
    capsys.readouterr()
    ours.write_text(ours.read_text().replace('"protocol": "ours"', '"protocol": "ours" '))
    assert evaluate.main(base) == 0   # the same evaluation: its own file is replaced
    assert f"wrote {ours}" in capsys.readouterr().out
    assert '"protocol": "ours" ' not in ours.read_text()

    other_root = tmp_path / "copy" / tree.name
    shutil.copytree(tree, other_root)
    (tmp_path / "mine.json").write_text('{"notes": 1}')
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    for args, message in [
            (["--predictions", str(pred), "--data-root", str(other_root)],
             f"metrics file {ours}: holds another evaluation's metrics (its data root is {tree}, "
             f"this one's {other_root}); name a file for this one with --out"),
            ([*base, "--out", str(authors)],
             "holds another evaluation's metrics (its protocol is authors, this one's ours)"),
            ([*base, "--out", str(pred)], "a file that evaluate.py --predictions did not write"),
            ([*base, "--out", str(tmp_path / "mine.json")], "did not write")]:
        assert evaluate.main(args) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
        assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()} == before
