"""demo.py on an image of the built-in scenes: detections, tree, plan, picture, robot grasp."""

import numpy as np

import demo


def test_demo_prints_plan_and_writes_picture(tiny, tiny_workdir, tmp_path, capsys):
    from pathlib import Path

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
    assert out.exists() and out.stat().st_size > 0


def test_demo_rejects_unknown_target(tiny_workdir, tiny, capsys):
    from pathlib import Path

    image = sorted((Path(tiny.data.root) / "JPEGImages").glob("*.jpg"))[0]
    assert demo.main(["--ckpt", str(tiny_workdir), "--image", str(image),
                      "--target", "giraffe"]) == 2
    assert "not a class of this model" in capsys.readouterr().err


def test_demo_writes_the_picture_in_the_working_directory(tiny, tiny_workdir, tmp_path,
                                                          monkeypatch, capsys):
    from pathlib import Path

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
