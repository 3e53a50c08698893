"""demo.py on an image of the built-in scenes: detections, tree, plan, picture, robot grasp;
and every mistake in its input: one sentence, an exit code, never a traceback or a wrong grasp."""

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import demo


def test_demo_prints_plan_and_writes_picture(tiny, tiny_workdir, tmp_path, capsys, monkeypatch):
    """The picture is the plan's (plan_picture.draw_plan of the printed order, with the grasp
    of the object the robot grasp takes), not the evaluation picture of the detections."""
    import re

    from mtgrasp_jax import plan_picture
    from mtgrasp_jax.evaluation.model_eval import draw_prediction

    drawn = []

    def recording(image, det, tree, order, target_index=None, grasp=None, **kw):
        picture = real(image, det, tree, order, target_index, grasp, **kw)
        drawn.append(dict(image=image, det=det, order=order, target_index=target_index,
                          grasp=grasp, picture=picture))
        return picture

    real = plan_picture.draw_plan
    monkeypatch.setattr(plan_picture, "draw_plan", recording)
    image = sorted((Path(tiny.data.root) / "JPEGImages").glob("*.jpg"))
    out = tmp_path / "plan.png"
    depth = np.full((96, 96), 0.8)
    np.save(tmp_path / "depth.npy", depth)
    rc = demo.main(["--ckpt", str(tiny_workdir), "--image", str(image[0]), "--target", "disc",
                    "--score", "0.0", "--depth", str(tmp_path / "depth.npy"),
                    "--intrinsics", "100,100,48,48", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "detections with score > 0.0" in printed
    assert "manipulation relationship tree" in printed
    assert "next: [" in printed and "order: " in printed
    assert "robot grasp (camera frame)" in printed
    (call,) = drawn
    written = cv2.imread(str(out))[:, :, ::-1]
    np.testing.assert_array_equal(written, call["picture"])
    assert call["order"] == [int(i) for i in re.findall(r"\[(\d+)\]", printed.split("order: ")[1]
                                                        .splitlines()[0])]
    det = call["det"]
    np.testing.assert_array_equal(call["grasp"], plan_picture.chosen_grasp(det, call["order"][0]))
    assert f"grasp object {call['order'][0]} " in printed    # the robot grasp's object
    evaluation = draw_prediction(call["image"], det, det.class_names, 0.0)
    assert written.shape != evaluation.shape or not np.array_equal(written, evaluation)


def test_demo_depth_of_another_resolution_with_its_own_intrinsics(tiny, tiny_workdir, tmp_path,
                                                                  capsys):
    """A 48x48 depth of the 96x96 image's viewpoint with --depth-intrinsics plans the grasp at
    the place the registered 96x96 depth gives (up to the coarser pixel grid)."""
    import re

    image = str(sorted((Path(tiny.data.root) / "JPEGImages").glob("*.jpg"))[0])
    np.save(tmp_path / "full.npy", np.full((96, 96), 0.8))
    np.save(tmp_path / "half.npy", np.full((48, 48), 0.8))
    base = ["--ckpt", str(tiny_workdir), "--image", image, "--score", "0.0",
            "--intrinsics", "100,100,48,48", "--out", str(tmp_path / "plan.png")]
    positions = []
    for extra in (["--depth", str(tmp_path / "full.npy")],
                  ["--depth", str(tmp_path / "half.npy"), "--depth-intrinsics", "50,50,24,24"]):
        assert demo.main(base + extra) == 0
        printed = capsys.readouterr().out
        assert "robot grasp (camera frame)" in printed
        positions.append([float(v) for v in re.search(r" at \[([^\]]+)\]", printed)[1].split()])
    assert positions[0][2] == positions[1][2] == 0.8
    # one 48x48 pixel is 2 image pixels: 2 * 0.8 / 100 m
    np.testing.assert_allclose(positions[1], positions[0], atol=0.016)


def test_demo_rejects_unknown_target(tiny_workdir, tiny, capsys):
    image = sorted((Path(tiny.data.root) / "JPEGImages").glob("*.jpg"))[0]
    assert demo.main(["--ckpt", str(tiny_workdir), "--image", str(image),
                      "--target", "giraffe"]) == 2
    assert "not a class of this model" in capsys.readouterr().err


def test_demo_writes_the_picture_in_the_working_directory(tiny, tiny_workdir, tmp_path,
                                                          monkeypatch, capsys):
    image = sorted((Path(tiny.data.root) / "JPEGImages").glob("*.jpg"))[1]
    beside = image.with_name(image.stem + "_plan.png")
    run_dir = tmp_path / "here"
    run_dir.mkdir()
    monkeypatch.chdir(run_dir)
    assert demo.main(["--ckpt", str(tiny_workdir), "--image", str(image), "--score", "0.0"]) == 0
    assert (run_dir / f"{image.stem}_plan.png").stat().st_size > 0
    assert f"wrote {image.stem}_plan.png" in capsys.readouterr().out
    assert not beside.exists()                 # the dataset's JPEGImages/ stays untouched
    assert sorted(p.name for p in run_dir.iterdir()) == [f"{image.stem}_plan.png"]


# ---------------------------------------------------------------------------------------------
# Bad input: one sentence "error: ..." naming the file (and field), exit code 2, checked before
# the checkpoint is loaded (these tests need none: a workdir with a config.json is enough).

ROOT = Path(__file__).resolve().parents[1]
SIZE = 32                              # the hand-made RGB image is SIZE x SIZE
GOOD_K = "40,40,16,16"


def _calibration(points_cam, k=(40.0, 40.0, 16.0, 16.0)):
    fx, fy, cx, cy = k
    p = np.asarray(points_cam, float)
    uv = np.stack([fx * p[:, 0] / p[:, 2] + cx, fy * p[:, 1] / p[:, 2] + cy], 1)
    return {"image_points": uv.tolist(), "depths": p[:, 2].tolist(),
            "robot_points": (p + [0.5, 0, 0]).tolist()}


GOOD_POINTS = [[0, 0, 1.0], [0.1, 0, 0.9], [0, 0.1, 1.1], [0.1, 0.1, 0.8], [0.05, 0.02, 0.95]]


@pytest.fixture()
def inputs(tmp_path, monkeypatch):
    """A fake workdir, an RGB image and good depth/calibration files; loading a checkpoint
    fails the test (every check here must come first)."""
    import mtgrasp_jax.inference

    def no_checkpoint(*a, **k):
        raise AssertionError("the checkpoint was loaded before the input was checked")

    monkeypatch.setattr(mtgrasp_jax.inference.Predictor, "from_workdir", no_checkpoint)
    ckpt = tmp_path / "w"
    ckpt.mkdir()
    (ckpt / "config.json").write_text("{}")
    image = tmp_path / "rgb.png"
    cv2.imwrite(str(image), np.full((SIZE, SIZE, 3), 128, np.uint8))
    np.save(tmp_path / "depth.npy", np.full((SIZE, SIZE), 0.8))
    (tmp_path / "calib.json").write_text(json.dumps(_calibration(GOOD_POINTS)))
    return tmp_path, ["--ckpt", str(ckpt), "--image", str(image),
                      "--out", str(tmp_path / "out.png")]


def _error(capsys, argv):
    rc = demo.main(argv)
    got = capsys.readouterr()
    return rc, got.out, got.err


def _write(tmp_path, name, data):
    p = tmp_path / name
    if isinstance(data, np.ndarray) and name.endswith(".npy"):
        np.save(p, data)
    elif isinstance(data, np.ndarray):
        assert cv2.imwrite(str(p), data)
    elif isinstance(data, bytes):
        p.write_bytes(data)
    else:
        p.write_text(data if isinstance(data, str) else json.dumps(data))
    return str(p)


DEPTH_CASES = {
    "missing": (None, "no such file"),
    "corrupt.npy": (b"this is not numpy", "not a readable .npy file"),
    "rank3.npy": (np.full((SIZE, SIZE, 2), 0.8), r"must be an (H, W) image, got shape (32, 32, 2)"),
    "mask.npy": (np.ones((SIZE, SIZE), bool), "bool array (a mask?)"),
    "mm.npy": (np.full((SIZE, SIZE), 800, np.uint16), "integers (uint16) of unknown unit"),
    "mm_as_float.npy": (np.full((SIZE, SIZE), 800.0), "median depth 800 m looks like millimetres"),
    "zeros.npy": (np.zeros((SIZE, SIZE)), "no valid depth pixel"),
    "nan.npy": (np.full((SIZE, SIZE), np.nan), "no valid depth pixel"),
    "small.npy": (np.full((10, 10), 0.8), "10x10 pixels but the image"),
    "eight_bit.png": (np.full((SIZE, SIZE), 200, np.uint8),
                      "uint8 pixels; a depth image file must be 16-bit"),
    "colour.png": (np.full((SIZE, SIZE, 3), 800, np.uint16), "3-channel image"),
    "corrupt.png": (b"\x89PNG garbage", "not a readable image"),
    "zeros.png": (np.zeros((SIZE, SIZE), np.uint16), "no valid depth pixel"),
}


@pytest.mark.parametrize("name", sorted(DEPTH_CASES))
def test_bad_depth_is_one_sentence_and_exit_2(inputs, capsys, name):
    tmp_path, base = inputs
    data, message = DEPTH_CASES[name]
    path = str(tmp_path / name) if data is None else _write(tmp_path, name, data)
    rc, out, err = _error(capsys, base + ["--depth", path, "--intrinsics", GOOD_K])
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith(f"error: --depth {path}: ")
    assert message in err
    assert out == ""                               # no detections, no grasp: nothing ran


def test_depth_of_another_size_is_refused_and_no_grasp(inputs, capsys):
    """The issue's case: a 10x10 depth for a larger image used to give a grasp elsewhere."""
    tmp_path, base = inputs
    path = _write(tmp_path, "small.npy", np.full((10, 10), 0.8))
    rc, out, err = _error(capsys, base + ["--depth", path, "--intrinsics", GOOD_K])
    assert rc == 2 and "robot grasp" not in out
    assert err == (f"error: --depth {path}: 10x10 pixels but the image {tmp_path / 'rgb.png'} "
                   "is 32x32; give a depth image registered pixel for pixel to the RGB image, "
                   "or the depth image's own intrinsics with --depth-intrinsics\n")
    # the depth image's own intrinsics are checked too (principal point inside the 10x10)
    rc, out, err = _error(capsys, base + ["--depth", path, "--intrinsics", GOOD_K,
                                          "--depth-intrinsics", "12.5,12.5,20,5"])
    assert rc == 2 and "principal point (20, 5) lies outside the 10x10 depth image" in err


@pytest.mark.parametrize("flag", ["--intrinsics", "--depth-intrinsics"])
@pytest.mark.parametrize("text,message", [
    ("40,40,16", "expected four numbers fx,fy,cx,cy, got 3"),
    ("40,40,16,16,1", "expected four numbers fx,fy,cx,cy, got 5"),
    ("40,40,a,16", "fx,fy,cx,cy must be numbers"),
    ("0,40,16,16", "intrinsics fx must be a positive finite number, got 0.0"),
    ("40,nan,16,16", "intrinsics fy must be a positive finite number, got nan"),
    ("40,40,16,-inf", "intrinsics cy must be a positive finite number, got -inf"),
])
def test_bad_intrinsics(inputs, capsys, flag, text, message):
    tmp_path, base = inputs
    argv = base + ["--depth", str(tmp_path / "depth.npy"), "--intrinsics", GOOD_K]
    if flag == "--intrinsics":
        argv[-1] = text
    else:
        argv += ["--depth-intrinsics", text]
    rc, out, err = _error(capsys, argv)
    assert rc == 2 and out == ""
    assert err == f"error: {flag} {text!r}: {message}\n"


def test_intrinsics_of_another_resolution(inputs, capsys):
    tmp_path, base = inputs
    rc, _, err = _error(capsys, base + ["--depth", str(tmp_path / "depth.npy"),
                                        "--intrinsics", "80,80,63.5,31.5"])
    assert rc == 2
    assert "--intrinsics '80,80,63.5,31.5': the principal point (63.5, 31.5) lies outside the " \
           "32x32 image" in err


CALIBRATION_CASES = {
    "not_json": ("{image_points: ", "not JSON"),
    "list": ([1, 2, 3], "expected a JSON object"),
    "no_depths": ({k: v for k, v in _calibration(GOOD_POINTS).items() if k != "depths"},
                  "no 'depths' field"),
    "words": (dict(_calibration(GOOD_POINTS), depths=["far"] * 5),
              "'depths' must be [z, ...] of numbers"),
    "null": (dict(_calibration(GOOD_POINTS), depths=[1.0, None, 1, 1, 1]),
             "'depths' must be [z, ...] of numbers"),
    "flat_robot": (dict(_calibration(GOOD_POINTS), robot_points=[1.0] * 5),
                   "'robot_points' must be [[x, y, z], ...], got an array of shape (5,)"),
    "counts": (dict(_calibration(GOOD_POINTS), depths=[1.0] * 4),
               "one entry per reference point, got 5, 4 and 5"),
    "three": (_calibration(GOOD_POINTS[:3]), "need at least 4 point pairs"),
    "coplanar": (_calibration([[0, 0, 1.0], [0.1, 0, 1.0], [0, 0.1, 1.0], [0.1, 0.1, 1.0]]),
                 "3D source points are coplanar"),
    "behind": (dict(_calibration(GOOD_POINTS), depths=[1.0, -0.9, 1.1, 0.8, 0.95]),
               "depths must be positive and finite"),
}


@pytest.mark.parametrize("name", sorted(CALIBRATION_CASES) + ["missing"])
def test_bad_calibration(inputs, capsys, name):
    tmp_path, base = inputs
    if name == "missing":
        path, message = str(tmp_path / "nothing.json"), "no such file"
    else:
        data, message = CALIBRATION_CASES[name]
        path = _write(tmp_path, name + ".json", data)
    rc, out, err = _error(capsys, base + ["--depth", str(tmp_path / "depth.npy"),
                                          "--intrinsics", GOOD_K, "--calibration", path])
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith(f"error: --calibration {path}: ")
    assert message in err


@pytest.mark.parametrize("args,message", [
    (["--out", "{tmp}/plan.foo"], "--out {tmp}/plan.foo: OpenCV cannot write .foo images"),
    (["--out", "{tmp}/plan.exr"], "--out {tmp}/plan.exr: OpenCV cannot write .exr images"),
    (["--out", "{tmp}/no/such/dir/plan.png"],
     "--out {tmp}/no/such/dir/plan.png: no directory {tmp}/no/such/dir"),
    (["--out", "{tmp}"], "--out {tmp}: is a directory"),
    (["--image", "{tmp}/none.jpg"], "--image {tmp}/none.jpg: no such file"),
    (["--image", "{tmp}/calib.json"], "--image {tmp}/calib.json: unreadable image"),
    (["--ckpt", "{tmp}"], "--ckpt {tmp}: not a training workdir (no config.json)"),
    (["--depth", "{tmp}/depth.npy"], "--depth needs --intrinsics fx,fy,cx,cy"),
    (["--intrinsics", GOOD_K], "--intrinsics is only used with --depth"),
    (["--calibration", "{tmp}/calib.json"], "--calibration is only used with --depth"),
    (["--score", "nan"], "--score nan: must be a finite number"),
])
def test_bad_arguments(inputs, capsys, args, message):
    tmp_path, base = inputs
    args = [a.format(tmp=tmp_path) for a in args]
    argv = list(base)
    for flag, value in zip(args[::2], args[1::2], strict=True):
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    rc, out, err = _error(capsys, argv)
    assert rc == 2 and out == ""
    assert err.startswith(f"error: {message.format(tmp=tmp_path)}")
    assert err.count("\n") == 1


def test_good_inputs_reach_the_checkpoint(inputs, capsys):
    """The same files pass every check: the (patched) checkpoint loader is reached."""
    tmp_path, base = inputs
    with pytest.raises(AssertionError, match="checkpoint was loaded"):
        demo.main(base + ["--depth", str(tmp_path / "depth.npy"), "--intrinsics", GOOD_K,
                          "--calibration", str(tmp_path / "calib.json")])
    _write(tmp_path, "mm.png", np.full((SIZE, SIZE), 800, np.uint16))
    with pytest.raises(AssertionError, match="checkpoint was loaded"):
        demo.main(base + ["--depth", str(tmp_path / "mm.png"), "--intrinsics", GOOD_K])
    with pytest.raises(AssertionError, match="checkpoint was loaded"):
        demo.main(base + ["--depth", _write(tmp_path, "small.npy", np.full((10, 10), 0.8)),
                          "--intrinsics", GOOD_K, "--depth-intrinsics", "12.5,12.5,5,5"])


def _run(args):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, str(ROOT / "demo.py"), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)


def test_help_and_a_bad_input_reach_stderr_without_a_traceback(inputs):
    tmp_path, base = inputs
    got = _run(["--help"])
    assert got.returncode == 0 and "Traceback" not in got.stderr
    assert "--depth-intrinsics" in got.stdout and "--calibration" in got.stdout
    got = _run(base + ["--depth", str(tmp_path / "depth.npy"), "--intrinsics", "40,40,16"])
    assert got.returncode == 2
    assert "Traceback" not in got.stderr
    assert got.stderr == "error: --intrinsics '40,40,16': expected four numbers fx,fy,cx,cy, " \
                         "got 3\n"
    assert got.stdout == ""


def test_demo_without_a_usable_normal_exits_1_without_a_grasp(tiny, tiny_workdir, tmp_path,
                                                              capsys):
    """A depth with one valid pixel passes the checks, but no surface normal can be estimated
    around it: one sentence, exit code 1, no robot grasp (the picture is still written)."""
    image = sorted((Path(tiny.data.root) / "JPEGImages").glob("*.jpg"))[0]
    depth = np.full((96, 96), np.nan)
    depth[5, 5] = 0.8
    np.save(tmp_path / "one.npy", depth)
    out = tmp_path / "plan.png"
    rc = demo.main(["--ckpt", str(tiny_workdir), "--image", str(image), "--score", "0.0",
                    "--depth", str(tmp_path / "one.npy"), "--intrinsics", "100,100,48,48",
                    "--out", str(out)])
    got = capsys.readouterr()
    assert rc == 1
    assert "robot grasp (" not in got.out and out.stat().st_size > 0
    assert got.err.count("\n") == 1
    assert got.err.startswith(f"error: no robot grasp for --depth {tmp_path / 'one.npy'}: no "
                              "surface normal available")
