"""The benchmark CLI: one JSON row per scene type, the table, the strip; one error line when
the GL library or mujoco is missing."""

import json

import pytest

import mtgrasp_jax.sim.gl as gl
from mtgrasp_jax.sim import benchmark


@pytest.mark.gl
def test_ground_truth_benchmark_json_has_one_row_per_scene_type(tmp_path, capsys):
    out = tmp_path / "b.json"
    rc = benchmark.main(["--episodes", "1", "--max-steps", "2", "--out", str(out),
                         "--no-progress", "--seed", "3"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Table III" in text and "paper: ours" in text and "90.6%" in text
    report = json.loads(out.read_text())
    assert [r["scene_type"] for r in report["table"]] == ["cluttered", "familiar", "complex"]
    for row in report["table"]:
        gt = row["ground-truth"]
        assert gt["episodes"] == 1
        assert gt["successes"] + sum(gt["causes"].values()) == 1
    assert report["rows"] == ["ground-truth"]
    assert set(report["timings_per_step_s"]["ground-truth"]) >= {"render", "inference",
                                                                  "runtime", "physics"}
    assert (tmp_path / "b_strip.png").stat().st_size > 1000


def test_model_rows_need_a_checkpoint(capsys):
    with pytest.raises(SystemExit):
        benchmark.main(["--rows", "model"])
    assert "--ckpt" in capsys.readouterr().err


def test_missing_gl_library_gives_one_line(monkeypatch, tmp_path, capsys):
    def no_gl(*a, **k):
        raise ImportError("libOSMesa.so.8: cannot open shared object file")

    monkeypatch.setattr(gl, "_CONTEXT", None)
    monkeypatch.setattr(gl, "_FAILURE", None)
    monkeypatch.setattr(gl.mujoco(), "GLContext", no_gl)
    rc = benchmark.main(["--episodes", "1", "--scene-types", "familiar", "--no-progress",
                         "--out", str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1
    assert err[0].startswith("error: cannot open an offscreen OpenGL context")
    assert "libosmesa6" in err[0] and "MUJOCO_GL=osmesa" in err[0]


def test_missing_mujoco_gives_one_sentence(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "mujoco", None)     # import mujoco -> ImportError
    with pytest.raises(gl.SimUnavailable, match=r"pip install -e '\.\[sim\]'"):
        gl.mujoco()


def test_a_bad_checkpoint_gives_one_line(tmp_path, capsys):
    assert benchmark.main(["--ckpt", str(tmp_path / "none"), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: --ckpt {tmp_path / 'none'}: no such folder"]
