"""evaluate.py on bad input: one clear line on stderr, exit status 2, no traceback, and nothing
written (issue 34's cases for evaluate.py)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from vmrd_tree import grasp_corners, write_scene_tree

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
import evaluate  # noqa: E402

BOX = (10, 10, 60, 60)
SCENES = {"000001": [("box", 5, BOX, [], [])], "000002": [("apple", 1, BOX, [], [])]}


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return write_scene_tree(tmp_path_factory.mktemp("vmrd"), SCENES,
                            {"test": ["000001", "000002"]})


def det(box=BOX, score=0.9):
    return {"box": list(box), "class": "box", "score": score, "grasp": grasp_corners(BOX)}


def cli(capsys, args):
    """``evaluate.main(args)`` in this process: (exit status, stderr)."""
    try:
        rc = evaluate.main([str(a) for a in args])
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


def bad_file(tmp_path, text):
    path = tmp_path / "preds.json"
    path.write_text(text)
    return path


def assert_rejected(capsys, tmp_path, args, message):
    rc, err = cli(capsys, args)
    assert rc == 2, err
    assert message in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines[-1].startswith(("error: ", "evaluate.py: error: ")), err
    assert not list(tmp_path.glob("*metrics*.json"))


@pytest.mark.parametrize("where, value, message", [
    # a 401-digit integer: float() of it overflows
    ("box", [0, 0, 10 ** 400, 20], "detections[0].box[2]: expected a finite number, got an "
                                   "integer of 401 digits"),
    ("score", 10 ** 400, "detections[0].score[0]: expected a finite number, got an integer of "
                         "401 digits"),
])
def test_huge_integer_in_a_number(tree, tmp_path, capsys, where, value, message):
    d = det()
    d[where] = value
    path = bad_file(tmp_path, json.dumps({"000001": {"detections": [d]}}))
    assert_rejected(capsys, tmp_path, ["--predictions", path, "--data-root", tree],
                    f"preds.json: image 000001, {message}")


def test_huge_integer_as_a_relation_index(tree, tmp_path, capsys):
    obj = {"000001": {"detections": [det(), det()], "relations": [[0, 10 ** 400, "parent"]]}}
    path = bad_file(tmp_path, json.dumps(obj))
    assert_rejected(capsys, tmp_path, ["--predictions", path, "--data-root", tree],
                    "relations[0]: j = an integer of 401 digits is not a detection index (0..1)")


def test_integer_longer_than_python_reads(tree, tmp_path, capsys):
    # json raises ValueError (not JSONDecodeError) beyond sys.get_int_max_str_digits() (4300)
    text = '{"000001": {"detections": [{"box": [0, 0, ' + "9" * 5000 + ', 20]}]}}'
    path = bad_file(tmp_path, text)
    assert_rejected(capsys, tmp_path, ["--predictions", path, "--data-root", tree],
                    f"preds.json: cannot be read: an integer in it has more than "
                    f"{sys.get_int_max_str_digits()} digits")


def test_deeply_nested_json(tree, tmp_path, capsys):
    path = bad_file(tmp_path, "[" * 200000 + "]" * 200000)  # RecursionError in json
    assert_rejected(capsys, tmp_path, ["--predictions", path, "--data-root", tree],
                    "preds.json: cannot be read: its JSON is nested too deeply")


def test_too_many_detections_in_one_image(tree, tmp_path, capsys):
    from mtgrasp_jax.evaluation.predictions import MAX_DETECTIONS_PER_IMAGE

    n = MAX_DETECTIONS_PER_IMAGE + 1
    path = bad_file(tmp_path, json.dumps({"000001": {"detections": [det()] * n}}))
    assert_rejected(capsys, tmp_path, ["--predictions", path, "--data-root", tree],
                    f"image 000001, detections: {n} detections, more than the "
                    f"{MAX_DETECTIONS_PER_IMAGE} per image that are read")
    # exactly the cap is read (and every pair of the 1000 is scored, all in one class)
    path.write_text(json.dumps({"000001": {"detections": [det()] * (n - 1)}}))
    rc, err = cli(capsys, ["--predictions", path, "--data-root", tree])
    assert rc == 0, err
    m = json.loads((tmp_path / "preds_metrics.json").read_text())
    assert m["rel_fp"] == (n - 1) * (n - 2) // 2


@pytest.mark.parametrize("value, expected", [
    ("nan", "a finite number"), ("inf", "a finite number"), ("-inf", "a finite number"),
    ("half", "a number")])
def test_relation_threshold_must_be_a_finite_number(tree, tmp_path, capsys, value, expected):
    path = bad_file(tmp_path, "{}")
    assert_rejected(capsys, tmp_path, ["--predictions", path, "--data-root", tree,
                                       f"--relation-score-threshold={value}"],
                    f"argument --relation-score-threshold: expected {expected}, got {value!r}")


def test_pictures_and_step_must_not_be_negative(tmp_path, capsys):
    for flag in ("--pictures", "--step"):
        rc, err = cli(capsys, ["--ckpt", tmp_path, flag, "-1"])
        assert rc == 2 and f"argument {flag}: expected an integer >= 0, got '-1'" in err


def test_out_is_a_directory_or_under_a_file(tree, tmp_path, capsys):
    # the predictions are malformed too: --out is checked first, before anything is read
    path = bad_file(tmp_path, "{nope")
    (tmp_path / "adir").mkdir()
    assert_rejected(capsys, tmp_path, ["--predictions", path, "--data-root", tree, "--out",
                                       tmp_path / "adir"],
                    f"--out {tmp_path / 'adir'}: is a directory")
    (tmp_path / "afile").write_text("x")
    under = tmp_path / "afile" / "sub" / "m.json"
    assert_rejected(capsys, tmp_path, ["--predictions", path, "--data-root", tree, "--out",
                                       under],
                    f"--out {under}: {tmp_path / 'afile'} is a file, so nothing can be written "
                    "under it")
    # the default metrics path beside the predictions, when a directory holds that name
    (tmp_path / "preds_metrics.json").mkdir()
    rc, err = cli(capsys, ["--predictions", path, "--data-root", tree])
    assert rc == 2 and f"{tmp_path / 'preds_metrics.json'}: is a directory" in err
    (tmp_path / "preds_metrics.json").rmdir()
    # --ckpt: --out is a folder, DIR/eval too: checked before any checkpoint is looked for
    ckpt = tmp_path / "run"
    ckpt.mkdir()
    rc, err = cli(capsys, ["--ckpt", ckpt, "--out", tmp_path / "afile"])
    assert rc == 2 and f"--out {tmp_path / 'afile'}: is a file, not a folder" in err
    rc, err = cli(capsys, ["--ckpt", ckpt, "--out", tmp_path / "m.json"])
    assert rc == 2 and "with --ckpt, --out names the folder" in err
    (ckpt / "eval").write_text("x")
    rc, err = cli(capsys, ["--ckpt", ckpt])
    assert rc == 2 and f"{ckpt / 'eval'}: is a file, not a folder" in err
    assert not (tmp_path / "m.json").exists()


def test_missing_or_directory_predictions(tree, tmp_path, capsys):
    assert_rejected(capsys, tmp_path, ["--predictions", tmp_path / "none.json", "--data-root",
                                       tree], "none.json: no such file")
    assert_rejected(capsys, tmp_path, ["--predictions", tmp_path, "--data-root", tree],
                    f"--predictions {tmp_path}: is a directory")


def test_node_id_beyond_int32(tmp_path, capsys):
    big = 2 ** 31
    root = write_scene_tree(tmp_path / "t", {"000001": [("box", big, BOX, [], [])]},
                            {"test": ["000001"]})
    path = bad_file(tmp_path, "{}")
    rc, err = cli(capsys, ["--predictions", path, "--data-root", root])
    assert rc == 2, err
    assert "000001.xml" in err and str(big) in err
    assert not list(tmp_path.glob("*metrics*.json"))


def test_split_listing_an_id_twice(tmp_path, capsys):
    root = write_scene_tree(tmp_path / "t", SCENES, {"test": ["000001", "000002", "000001"]})
    path = bad_file(tmp_path, json.dumps({"000001": {"detections": [det()]}}))
    for mode in ("ours", "authors"):
        assert_rejected(capsys, tmp_path, ["--predictions", path, "--data-root", root,
                                           "--protocol", mode],
                        f"{root / 'ImageSets' / 'Main' / 'test.txt'}:3: id '000001' listed "
                        "twice (first on line 1)")


@pytest.mark.parametrize("text, message", [
    ("[" * 200000 + "]" * 200000, "nested too deeply"),
    ('{"000001": {"detections": [{"box": [0, 0, ' + "9" * 5000 + ', 20]}]}}', "digits"),
    (json.dumps({"000001": {"detections": [det(score=10 ** 400)]}}), "401 digits"),
])
def test_process_exit_status_and_stderr(tree, tmp_path, text, message):
    """The real process: status 2 and one error line, no traceback."""
    path = bad_file(tmp_path, text)
    proc = subprocess.run(
        [sys.executable, str(REPO / "evaluate.py"), "--predictions", str(path), "--data-root",
         str(tree)], capture_output=True, text=True, cwd=tmp_path, timeout=120,
        env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
