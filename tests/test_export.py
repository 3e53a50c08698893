"""The exported inference function, loaded in a fresh process that imports no model code,
gives the in-process outputs."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mtgrasp_jax.export import export_workdir
from mtgrasp_jax.export import main as export_main
from mtgrasp_jax.inference import Predictor

REPO = Path(__file__).resolve().parents[1]


def test_exported_artifact_matches_in_process_outputs(tiny, tiny_workdir, tmp_path):
    out = tmp_path / "exported"
    assert export_main(["--ckpt", str(tiny_workdir), "--out", str(out)]) == 0
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["canvas"] == list(tiny.data.canvas)
    assert meta["class_names"][0] == "__background__"
    assert {"boxes", "scores", "grasps", "relations"} <= set(meta["outputs"])

    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (80, 120, 3), dtype=np.uint8)
    np.save(tmp_path / "image.npy", image)
    want = Predictor.from_workdir(tiny_workdir)(image)

    script = textwrap.dedent(f"""
        import sys, numpy as np
        from mtgrasp_jax.runtime.exported import ExportedModel
        m = ExportedModel.load({str(out)!r})
        p = m(np.load({str(tmp_path / 'image.npy')!r}))
        np.savez({str(tmp_path / 'got.npz')!r}, boxes=p.boxes, scores=p.scores,
                 classes=p.classes, grasps=p.grasps, relation_probs=p.relation_probs)
        bad = [k for k in sys.modules if k.startswith(("mtgrasp_jax.model", "mtgrasp_jax.training",
               "mtgrasp_jax.inference", "flax", "optax"))]
        assert not bad, bad
        print("OK")
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))  # this checkout's package
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300, env=env)
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stderr[-3000:]
    got = np.load(tmp_path / "got.npz")
    assert got["boxes"].shape == want.boxes.shape
    np.testing.assert_array_equal(got["classes"], want.classes)
    np.testing.assert_allclose(got["boxes"], want.boxes, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(got["scores"], want.scores, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got["grasps"], want.grasps, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(got["relation_probs"], want.relation_probs, atol=1e-6)


def test_export_replaces_the_folder_whole(tiny_workdir, tmp_path, monkeypatch):
    """An earlier export is replaced whole: a failed export leaves it as it was (and nothing
    else behind), a successful one rewrites it; a folder with a file of the user's is refused
    before anything is loaded, and keeps the file."""
    out = tmp_path / "exported"
    export_workdir(tiny_workdir, out)
    meta_path = out / "metadata.json"
    meta_path.write_text(json.dumps({**json.loads(meta_path.read_text()), "checkpoint": "old"}))

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", fail)
    with pytest.raises(OSError, match="disk full"):
        export_workdir(tiny_workdir, out)
    assert json.loads(meta_path.read_text())["checkpoint"] == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["exported"]
    monkeypatch.undo()
    meta = export_workdir(tiny_workdir, out)
    assert sorted(p.name for p in out.iterdir()) == ["metadata.json", "predict.jaxexport",
                                                     "weights.npz"]
    assert [p.name for p in tmp_path.iterdir()] == ["exported"]
    written = json.loads(meta_path.read_text())
    assert written["num_weights"] == meta["num_weights"]
    assert written["checkpoint"] == str(tiny_workdir.absolute())
    (out / "stale.txt").write_text("mine")
    with pytest.raises(ValueError, match="it holds stale.txt, which the export does not write"):
        export_workdir(tiny_workdir, out)
    assert (out / "stale.txt").read_text() == "mine"
