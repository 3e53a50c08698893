"""Inference: the jitted predict compiles once, outputs map back to original pixels, the two
directions of a pair are combined as documented, and evaluate.py --ckpt runs end to end."""

import json

import jax
import numpy as np

from mtgrasp_jax.inference import Predictor, make_predict_fn, unpad
from mtgrasp_jax.labels import CHILD, NONE, PARENT, combine_directions
from mtgrasp_jax.reasoning.relation import ordered_pairs, pairs_to_matrix
from mtgrasp_jax.runtime.prediction import relation_matrix


def test_combine_directions_matches_numpy_transcription():
    rng = np.random.default_rng(0)
    p = rng.dirichlet(np.ones(3), size=(2, 4, 4)).astype(np.float32)
    got = np.asarray(jax.jit(lambda x: combine_directions(x, xp=jax.numpy))(p))
    for b in range(2):
        for i in range(4):
            for j in range(4):
                want = [(p[b, i, j, PARENT] + p[b, j, i, CHILD]) / 2,
                        (p[b, i, j, CHILD] + p[b, j, i, PARENT]) / 2,
                        (p[b, i, j, NONE] + p[b, j, i, NONE]) / 2]
                np.testing.assert_allclose(got[b, i, j], want, rtol=1e-6)
    np.testing.assert_allclose(got[..., PARENT], np.swapaxes(got[..., CHILD], 1, 2), rtol=1e-6)


def test_pairs_to_matrix_places_every_ordered_pair():
    pi, pj = ordered_pairs(4)
    assert len(pi) == 12 and not np.any(pi == pj)
    vals = np.arange(12, dtype=np.float32)[None] + 1
    m = np.asarray(pairs_to_matrix(vals, 4))
    for n, (i, j) in enumerate(zip(pi, pj, strict=True)):
        assert m[0, i, j] == n + 1
    assert np.all(np.diag(m[0]) == 0)


def test_unpad_maps_to_original_pixels_and_expands_relations():
    d, n = 2, 4
    probs = np.zeros((1, d, d, 3))
    probs[0, 0, 1] = [0.7, 0.2, 0.1]
    probs[0, 1, 0] = [0.2, 0.7, 0.1]
    out = dict(
        valid=np.array([[True, True, True, False]]),
        boxes=np.arange(16, dtype=np.float32).reshape(1, n, 4),
        classes=np.array([[3, 1, 2, 0]]), scores=np.array([[0.9, 0.8, 0.3, 0.0]]),
        grasps=np.tile(np.array([10.0, 20.0, 8.0, 4.0, 30.0]), (1, n, 2, 1)),
        grasp_scores=np.full((1, n, 2), 0.5),
        relations=probs, relation_valid=np.array([[[False, True], [True, False]]]))
    p = unpad(out, 0, scale=0.5, class_names=('bg', 'a', 'b', 'c'))
    np.testing.assert_allclose(p.boxes, np.arange(12).reshape(3, 4) * 2.0)
    np.testing.assert_allclose(p.grasps[0, 0], [20, 40, 16, 8, 30])  # theta unchanged
    assert p.relation_probs.shape == (3, 3, 3)
    rel = relation_matrix(p)
    assert rel[0, 1] == PARENT and rel[1, 0] == CHILD
    assert rel[0, 2] == NONE and rel[2, 0] == NONE
    np.testing.assert_allclose(p.relation_probs[2, 0], [0, 0, 1])


def test_predict_compiles_once_and_predictor_handles_any_size(tiny, tiny_workdir):
    predictor = Predictor.from_workdir(tiny_workdir)
    rng = np.random.default_rng(0)
    for shape in [(96, 96, 3), (60, 130, 3), (200, 80, 3)]:
        img = rng.integers(0, 255, shape, dtype=np.uint8)
        p = predictor(img)
        assert p.boxes.shape[1:] == (4,) and p.grasps.shape[1:] == (tiny.model.grasp.top_n, 5)
        if len(p.boxes):
            assert np.all(p.boxes[:, [0, 2]] <= shape[1] + 1e-3)
            assert np.all(p.boxes[:, [1, 3]] <= shape[0] + 1e-3)
    assert predictor.predict_fn._cache_size() == 1
    fn = make_predict_fn(predictor.model)
    canvas, size, _ = predictor.prepare(rng.integers(0, 255, (96, 96, 3), dtype=np.uint8))
    a = jax.device_get(fn(predictor.variables, canvas[None], size[None]))
    b = jax.device_get(fn(predictor.variables, canvas[None] * 0.5, size[None]))
    assert fn._cache_size() == 1
    assert set(a) == set(b)


def test_evaluate_cli_on_a_checkpoint(tiny, tiny_workdir, tmp_path, capsys):
    import shutil

    import evaluate

    shutil.copytree(tiny_workdir, tmp_path / "w")
    assert evaluate.main(["--ckpt", str(tmp_path / "w"), "--pictures", "2",
                          "--gt-box-relations"]) == 0
    printed = capsys.readouterr().out
    assert "Table I" in printed and "Table II" in printed
    assert "Relation head on the ground-truth boxes" in printed
    metrics = json.loads((tmp_path / "w" / "eval" / "metrics.json").read_text())
    g = metrics["gt_box_relations"]
    assert 0 <= g["pair_acc"] <= 100
    assert g["num_images"] + g["skipped_images"] <= tiny.data.synthetic.num_test
    assert sum(map(sum, g["confusion"])) == g["num_pairs"] > 0
    for key in ("det_map_voc07", "det_map_all_points", "map_with_grasp", "obj_recall",
                "obj_precision", "image_acc", "image_acc_by_count", "num_images", "fps"):
        assert key in metrics, key
    assert metrics["num_images"] == tiny.data.synthetic.num_test
    assert metrics["fps"] > 0
    pictures = sorted((tmp_path / "w" / "eval").glob("*.png"))
    assert len(pictures) == 2
    # The saved predictions score to the same numbers through --predictions.
    preds = tmp_path / "w" / "eval" / "predictions.json"
    assert evaluate.main(["--predictions", str(preds), "--data-root", tiny.data.root,
                          "--classes", "synthetic", "--out", str(tmp_path / "m2.json")]) == 0
    m2 = json.loads((tmp_path / "m2.json").read_text())
    for key in ("det_map_voc07", "map_with_grasp", "obj_recall", "image_acc"):
        assert abs(m2[key] - metrics[key]) < 1e-9, key


def test_relation_matrix_is_mirrored_even_on_ties():
    from mtgrasp_jax.runtime.detections import Detections

    rng = np.random.default_rng(1)
    n = 5
    probs = rng.dirichlet(np.ones(3), size=(n, n))
    probs[0, 1] = probs[1, 0] = [0.4, 0.4, 0.2]  # an exact PARENT/CHILD tie
    det = Detections(boxes=np.tile([0, 0, 10, 10.0], (n, 1)), classes=np.ones(n, int),
                     scores=np.ones(n), grasps=np.zeros((n, 1, 5)), grasp_scores=np.zeros((n, 1)),
                     relation_probs=probs, class_names=("bg", "x"))
    rel = relation_matrix(det)
    mirror = {PARENT: CHILD, CHILD: PARENT, NONE: NONE}
    for i in range(n):
        assert rel[i, i] == NONE
        for j in range(i + 1, n):
            assert rel[i, j] == np.argmax(probs[i, j])
            assert rel[j, i] == mirror[rel[i, j]]


def test_refine_boxes_is_a_second_head_pass_with_averaged_probabilities(tiny_workdir):
    """test.refine_boxes: predict equals the composition written out here (NumPy for the
    refinement: best foreground class, its decoded and clipped box, the mean of the two
    passes' probabilities), and it changes the detections."""
    import copy

    from mtgrasp_jax.geometry.boxes import decode
    from mtgrasp_jax.model.network import MultiTaskNet, build_model

    predictor = Predictor.from_workdir(tiny_workdir)
    config = copy.deepcopy(predictor.config)
    config.model.test.refine_boxes = True
    model = build_model(config)
    v = predictor.variables
    rng = np.random.default_rng(3)
    canvas, size, _ = predictor.prepare(rng.integers(0, 255, (96, 96, 3), dtype=np.uint8))
    images, sizes = canvas[None], size[None]

    def first_pass(m, images, sizes):
        feats = m.extract(images)
        rpn_logits, rpn_deltas = m.rpn(feats)
        props, valid = m.propose(rpn_logits, rpn_deltas, sizes, m.cfg.rpn.pre_nms_test,
                                 m.cfg.rpn.post_nms_test)
        _, logits, deltas = m.object_outputs(feats, props)
        return feats, props, valid, logits, deltas

    feats, props, valid, logits, deltas = jax.device_get(
        model.apply(v, images, sizes, method=first_pass))
    p1 = np.exp(logits - logits.max(-1, keepdims=True))
    p1 /= p1.sum(-1, keepdims=True)
    best = p1[..., 1:].argmax(-1) + 1
    d = np.take_along_axis(deltas, best[..., None, None], axis=2)[:, :, 0]
    boxes = decode(d, props, tuple(config.model.roi.box_stds), xp=np)
    h, w = float(sizes[0, 0]), float(sizes[0, 1])
    boxes = np.stack([np.clip(boxes[..., 0], 0, w), np.clip(boxes[..., 1], 0, h),
                      np.clip(boxes[..., 2], 0, w), np.clip(boxes[..., 3], 0, h)], -1)

    def second_pass(m, feats, boxes):
        _, logits, deltas = m.object_outputs(feats, boxes)
        return logits, deltas

    logits2, deltas2 = jax.device_get(model.apply(v, feats, boxes.astype(np.float32),
                                                  method=second_pass))
    p2 = np.exp(logits2 - logits2.max(-1, keepdims=True))
    p2 /= p2.sum(-1, keepdims=True)
    mean = 0.5 * (p1 + p2)

    def detections(m, rois, valid, logits, deltas, sizes):
        return m.detections(rois, valid, logits, deltas, sizes, m.cfg.test.max_detections,
                             m.cfg.test.score_threshold)

    want = jax.device_get(model.apply(v, boxes.astype(np.float32), valid,
                                      np.log(mean).astype(np.float32), deltas2, sizes,
                                      method=detections))
    got = jax.device_get(jax.jit(lambda v, x, s: model.apply(
        v, x, s, method=MultiTaskNet.predict))(v, images, sizes))
    np.testing.assert_array_equal(got["valid"], want[3])
    ok = want[3]
    assert ok.any()
    np.testing.assert_array_equal(got["classes"][ok], want[1][ok])
    np.testing.assert_allclose(got["scores"][ok], want[2][ok], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(got["boxes"][ok], want[0][ok], rtol=1e-4, atol=1e-3)
    config.model.test.refine_boxes = False
    plain = jax.device_get(make_predict_fn(build_model(config))(v, images, sizes))
    assert not np.allclose(plain["scores"][ok], got["scores"][ok])
