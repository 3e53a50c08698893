"""``python -m mtgrasp_jax.inspect`` on malformed input: one line and exit status 2 before the
checkpoint is read (nothing written, nothing created in the workdir), the box rule of the
module's help, no pair, and a checkpoint whose BatchNorm statistics no network computes with.

The workdirs are tiny networks of configs/vmrd.py's layout with random weights, written as
``weights import-authors`` writes them (``weights.authors_workdir``); the one with a negative
running variance is built directly, as the importer now refuses such a file.
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from mtgrasp_jax.inspect import main

SIZE = 96   # the test image, W = H


def _workdir(path, cfg, negative_var: bool):
    from mtgrasp_jax.train_state.checkpoint import Checkpointer, save_config
    from mtgrasp_jax.weights import authors as A
    from mtgrasp_jax.weights import authors_workdir as AW

    cfg = cfg.copy_and_resolve_references()
    cfg.model.backbone_weights = ""
    _, abstract, rules = AW.network_rules(cfg)
    rng = np.random.default_rng(0)
    sd = {k: (rng.uniform(0.5, 2.0, s) if k.endswith("running_var")
              else rng.normal(0.0, 0.1, s)).astype(np.float32)
          for k, s in A.expected_authors_keys(rules).items()}
    converted = A.convert_authors_state_dict(sd, rules)
    if negative_var:
        bn = converted["frozen"]["backbone"]["layer1"]["block_0"]["bn2"]
        bn["var"] = bn["var"].copy()
        bn["var"][1] = -0.25
    state = AW.build_state(cfg, abstract, converted)
    path.mkdir()
    save_config(cfg, path)
    ckpt = Checkpointer(path)
    try:
        ckpt.save(0, state, {})
    finally:
        ckpt.close()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from tiny_setup import tiny_paper_config

    t = tmp_path_factory.mktemp("inspect_input")
    cfg = tiny_paper_config(t / "root")
    cfg.model.relation.hidden = (16, 16)   # the authors' two hidden relation layers
    cfg.model.grasp.head_width = 16        # and grasp trunk width C4 / 4
    _workdir(t / "wd", cfg, negative_var=False)
    _workdir(t / "wd_negative_var", cfg, negative_var=True)
    cv2.imwrite(str(t / "img.png"), np.full((SIZE, SIZE, 3), 128, np.uint8))
    boxes = np.array([[5, 6, 40, 50], [30, 20, 90, 70]], np.float32)
    np.save(t / "boxes.npy", boxes)
    return t, boxes


def run(capsys, t, *args, boxes="boxes.npy", image="img.png", ckpt="wd", out="o.npz"):
    argv = ["--ckpt", str(t / ckpt), "--image", str(t / image), "--boxes", str(t / boxes),
            "--out", str(t / out), *map(str, args)]
    rc = main(argv)
    o, err = capsys.readouterr()
    return rc, o, err


def refused(t, rc, out, err, name="o.npz"):
    assert rc == 2 and out == "", (rc, out, err)
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    assert not (t / name).exists()
    return err[len("error: "):].rstrip("\n")


def test_zero_byte_and_text_npy_are_named_for_what_they_are(files, capsys):
    t, _ = files
    (t / "zero.npy").write_bytes(b"")
    (t / "text.npy").write_text("5 6 40 50\n30 20 90 70\n")
    msg = refused(t, *run(capsys, t, boxes="zero.npy"))
    assert msg == f"--boxes {t / 'zero.npy'}: an empty file (0 bytes), not a .npy array " \
                  "(numpy.save writes one)"
    msg = refused(t, *run(capsys, t, boxes="text.npy"))
    assert msg == f"--boxes {t / 'text.npy'}: a text file (it begins '5 6 40 50'), not a .npy " \
                  "array (numpy.save writes one)"
    assert "pickle" not in msg


@pytest.mark.parametrize("case", ["shifted", "scaled", "x2_before_x1", "zero_area", "far"])
def test_boxes_that_break_the_rule_are_refused(files, capsys, case):
    t, boxes = files
    bad = {"shifted": boxes - 500, "scaled": boxes * 1e6,
           "x2_before_x1": boxes[:, [2, 1, 0, 3]], "zero_area": boxes[:, [0, 1, 0, 3]],
           "far": np.array([[5, 6, 40, 50], [30, 20, 2 * SIZE + 1, 70]], np.float32)}[case]
    np.save(t / f"{case}.npy", bad)
    msg = refused(t, *run(capsys, t, boxes=f"{case}.npy"))
    why = {"shifted": "box 0 (-495, -494, -460, -450) lies outside the 96 x 96 image; so do 1 "
                      "more",
           "scaled": "box 0 (5e+06, 6e+06, 4e+07, 5e+07) lies outside the 96 x 96 image; so do "
                     "1 more",
           "x2_before_x1": "box 0 (40, 6, 5, 50) has x2 <= x1 or y2 <= y1 (no area)",
           "zero_area": "box 0 (5, 6, 5, 50) has x2 <= x1 or y2 <= y1 (no area)",
           "far": "box 1 (30, 20, 193, 70) reaches more than one image size beyond the 96 x 96 "
                  "image (x in [-96, 192], y in [-96, 192])"}[case]
    assert msg.startswith(f"--boxes {t / f'{case}.npy'}: {why}"), msg


def test_a_box_past_the_edge_is_used_as_given_by_the_help_rule(files, capsys):
    t, _ = files
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "A box that extends past the image's edge is used as given, not clipped" in text
    assert "overlaps the image (x1 < W, x2 > 0, y1 < H, y2 > 0" in text
    edge = np.array([[-20, -10, 50, 60], [60, 40, 2 * SIZE, 2 * SIZE]], np.float32)
    np.save(t / "edge.npy", edge)
    rc, out, err = run(capsys, t, boxes="edge.npy", out="edge.npz")
    assert rc == 0, err
    np.testing.assert_array_equal(np.load(t / "edge.npz")["boxes_canvas"], edge)  # scale 1


def test_a_one_pixel_image_is_refused(files, capsys):
    t, _ = files
    cv2.imwrite(str(t / "one.png"), np.full((1, 1, 3), 128, np.uint8))
    msg = refused(t, *run(capsys, t, image="one.png"))
    assert msg.startswith(f"--image {t / 'one.png'}: a 1 x 1 image; the network needs at least "
                          "16 x 16 pixels")


def test_no_pair_gives_empty_relation_logits(files, capsys):
    """An empty --pairs (0, 2) and a single box (no ordered pair): relation_logits (0, 3)."""
    t, boxes = files
    np.save(t / "pairs0.npy", np.zeros((0, 2), np.int64))
    rc, _, err = run(capsys, t, "--pairs", t / "pairs0.npy", out="p0.npz")
    assert rc == 0, err
    z = np.load(t / "p0.npz")
    assert z["relation_logits"].shape == (0, 3) and z["cls_logits"].shape[0] == 2
    np.save(t / "one_box.npy", boxes[:1])
    rc, _, err = run(capsys, t, boxes="one_box.npy", out="b1.npz")
    assert rc == 0, err
    assert np.load(t / "b1.npz")["relation_logits"].shape == (0, 3)


def test_negative_running_variance_is_refused(files, capsys):
    t, _ = files
    msg = refused(t, *run(capsys, t, ckpt="wd_negative_var"))
    assert msg == (f"{t / 'wd_negative_var'}: the checkpoint of step 0 holds 1 BatchNorm "
                   "variance(s) with negative values (backbone/layer1/block_0/bn2/var); the "
                   "network's outputs would be NaN")


def test_workdir_arguments_name_the_folder_and_create_nothing(files, capsys, tmp_path):
    t, _ = files
    missing = tmp_path / "runs" / "missing"
    msg = refused(t, *run(capsys, t, ckpt=missing))
    assert msg == f"--ckpt {missing}: no such folder"
    no_ckpt = tmp_path / "no_ckpt"
    no_ckpt.mkdir()
    (no_ckpt / "config.json").write_bytes((t / "wd" / "config.json").read_bytes())
    msg = refused(t, *run(capsys, t, ckpt=no_ckpt))
    assert msg == f"--ckpt {no_ckpt}: no checkpoint in {no_ckpt / 'checkpoints'}"
    assert os.listdir(no_ckpt) == ["config.json"]
    # the library entry point evaluate.py and demo.py use creates nothing either
    from mtgrasp_jax.workdir import restore_workdir

    with pytest.raises(FileNotFoundError, match="no checkpoint in"):
        restore_workdir(no_ckpt)
    with pytest.raises(FileNotFoundError, match=f"{missing}: no such folder"):
        restore_workdir(missing)
    assert os.listdir(no_ckpt) == ["config.json"] and not missing.parent.exists()


def test_out_below_a_file_or_onto_an_input_is_refused_up_front(files, capsys):
    t, _ = files
    (t / "a_file").write_text("mine")
    msg = refused(t, *run(capsys, t, out="a_file/o.npz"), name="a_file/o.npz")
    assert msg == f"--out {t / 'a_file/o.npz'}: {t / 'a_file'} is a file, not a folder"
    rc, out, err = run(capsys, t, out="boxes.npy")
    assert rc == 2 and err == f"error: --out {t / 'boxes.npy'}: is the --boxes file; name " \
                              "another output\n"
    assert np.load(t / "boxes.npy").shape == (2, 4)
    # a folder where nothing can be created (Linux's /proc), an empty path: before any work
    rc = main(["--ckpt", str(t / "wd"), "--image", str(t / "img.png"), "--boxes",
               str(t / "boxes.npy"), "--out", "/proc/o.npz"])
    assert rc == 2 and capsys.readouterr().err == (
        "error: --out /proc/o.npz: cannot create a file in /proc (No such file or directory)\n")
    rc = main(["--ckpt", str(t / "wd"), "--image", str(t / "img.png"), "--boxes",
               str(t / "boxes.npy"), "--out", ""])
    assert rc == 2 and capsys.readouterr().err == ("error: --out: an empty path; name the output "
                                                   "file\n")


def test_an_unreadable_json_file_is_named_by_its_json_error(tmp_path):
    """The json scanner's internal StopIteration (its text the offset, "100") under a
    JSONDecodeError is not the reason given for a step that does not restore."""
    import json

    from mtgrasp_jax.train_state.checkpoint import _unreadable

    try:
        try:
            json.loads('{"a": ' + " " * 94)
        except json.JSONDecodeError as e:
            raise RuntimeError("orbax: could not read the metadata") from e
    except RuntimeError as e:
        error = e
    assert isinstance(error.__cause__.__context__, StopIteration)   # what json leaves there
    file, reason = _unreadable(tmp_path / "0", error)
    assert file == str(tmp_path / "0")
    assert reason == "Expecting value: line 1 column 101 (char 100)"
