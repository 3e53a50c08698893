"""``python -m mtgrasp_jax.inspect``: raw outputs on given boxes, in the documented layout, equal
to the network's own functions on the same inputs; bad inputs get one sentence and exit 2."""

import jax
import numpy as np
import pytest

from mtgrasp_jax.inference import Predictor
from mtgrasp_jax.inspect import inspect_outputs, main
from mtgrasp_jax.reasoning.relation import ordered_pairs


@pytest.fixture(scope="module")
def predictor(tiny_workdir):
    return Predictor.from_workdir(tiny_workdir)


def test_outputs_follow_the_documented_layout(predictor, tmp_path):
    cfg = predictor.config
    hc, wc = cfg.data.canvas
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (hc, wc, 3), dtype=np.uint8)   # the canvas size: no resize
    boxes = np.array([[5, 6, 40, 50], [30, 20, 90, 70], [10, 50, 60, 95]], np.float32)
    pairs = np.array([[2, 0], [0, 1], [1, 2]])
    out = inspect_outputs(predictor, image, boxes, pairs)
    n, c = len(boxes), predictor.model.num_classes
    g, k = cfg.model.roi.pool_size, cfg.model.grasp.k
    a = len(cfg.model.rpn.scales) * len(cfg.model.rpn.ratios)
    h, w = out["c4"].shape[1:3]
    assert out["c4"].shape[0] == 1 and out["rpn_objectness"].shape == (h * w * a,)
    assert out["rpn_deltas"].shape == (h * w * a, 4)
    assert out["cls_logits"].shape == (n, c) and out["box_deltas"].shape == (n, 4 * c)
    assert out["grasp_deltas"].shape == (n, g, g, k, 5)
    assert out["grasp_logits"].shape == (n, g, g, k, 2)
    assert out["relation_logits"].shape == (3, 3) and float(out["scale"]) == 1.0
    assert np.all((out["rpn_objectness"] > 0) & (out["rpn_objectness"] < 1))

    # the same values through the network's own entry points
    v = predictor.variables

    def direct(m, x, bx):
        feats = m.extract(x)
        _, logits, deltas = m.object_outputs(feats, bx)
        rel, _ = m.relation_outputs(feats, bx, np.ones((1, n), bool), x)
        return logits, deltas, rel

    logits, deltas, rel = jax.device_get(predictor.model.apply(
        v, image[None].astype(np.float32), boxes[None], method=direct))
    np.testing.assert_allclose(out["cls_logits"], logits[0], rtol=1e-5, atol=1e-6)
    # class c's deltas at 4c .. 4c + 3
    np.testing.assert_allclose(out["box_deltas"][:, 4 * 2:4 * 3], deltas[0, :, 2], rtol=1e-5,
                               atol=1e-6)
    pi, pj = ordered_pairs(n)
    for p, (i, j) in enumerate(pairs):
        q = int(np.flatnonzero((pi == i) & (pj == j))[0])
        np.testing.assert_allclose(out["relation_logits"][p], rel[0, q], rtol=1e-4, atol=1e-5)


def test_cli_writes_the_file_and_refuses_bad_input(tiny_workdir, tmp_path, capsys):
    import cv2

    img = tmp_path / "img.png"
    cv2.imwrite(str(img), np.full((96, 96, 3), 128, np.uint8))
    boxes = tmp_path / "boxes.npy"
    np.save(boxes, np.array([[5, 6, 40, 50], [30, 20, 90, 70]], np.float32))
    out = tmp_path / "out.npz"
    assert main(["--ckpt", str(tiny_workdir), "--image", str(img), "--boxes", str(boxes),
                 "--out", str(out)]) == 0
    z = np.load(out)
    assert z["relation_logits"].shape == (2, 3) and z["cls_logits"].shape[0] == 2
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((3, 5), np.float32))
    assert main(["--ckpt", str(tiny_workdir), "--image", str(img), "--boxes", str(bad),
                 "--out", str(tmp_path / "x.npz")]) == 2
    assert "boxes must be an (N, 4) array" in capsys.readouterr().err
    pairs = tmp_path / "pairs.npy"
    np.save(pairs, np.array([[0, 0]]))
    assert main(["--ckpt", str(tiny_workdir), "--image", str(img), "--boxes", str(boxes),
                 "--pairs", str(pairs), "--out", str(tmp_path / "x.npz")]) == 2
    assert "i != j" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()
