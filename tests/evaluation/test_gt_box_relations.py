"""The relation head on ground-truth boxes: the scoring (hand-worked) and the model path."""

import numpy as np

from mtgrasp_jax.data.record import SceneRecord
from mtgrasp_jax.evaluation.relations import gt_box_relation_scores
from mtgrasp_jax.labels import CHILD, NONE, PARENT

P, C, N = PARENT, CHILD, NONE


def _rec(image_id, rel):
    rel = np.asarray(rel, np.int32)
    n = len(rel)
    return SceneRecord(image_id=image_id, image_path="", height=10, width=10,
                       boxes=np.zeros((n, 4), np.float32), classes=np.ones(n, np.int32),
                       node_ids=np.arange(n, dtype=np.int32), grasps=np.zeros((0, 5), np.float32),
                       grasp_owner=np.zeros(0, np.int32), relations=rel)


def test_scores_hand_worked():
    # a: 3 objects, pairs (0,1)=P, (0,2)=N, (1,2)=C; the model gets (0,1) backwards.
    a = _rec("a", [[N, P, N], [C, N, C], [N, P, N]])
    a_pred = np.array([[N, C, N], [P, N, C], [N, P, N]])
    # b: 2 objects, (0,1)=N, predicted right.
    b = _rec("b", [[N, N], [N, N]])
    # c: 2 objects, (0,1)=C, missing from the predictions (no pair right).
    c = _rec("c", [[N, C], [P, N]])
    # d: one object: no pairs, not counted as an image.
    d = _rec("d", [[N]])
    s = gt_box_relation_scores([a, b, c, d], {"a": a_pred, "b": np.full((2, 2), N)})
    assert s["num_pairs"] == 5 and s["num_images"] == 3
    np.testing.assert_allclose(s["pair_acc"], 100 * 3 / 5)     # a: (0,2), (1,2); b: (0,1)
    np.testing.assert_allclose(s["on_top_acc"], 100 * 1 / 3)   # a: (0,1) wrong, (1,2) right; c
    np.testing.assert_allclose(s["image_acc"], 100 * 1 / 3)    # only b
    conf = np.array(s["confusion"])
    assert conf[P, C] == 1 and conf[N, N] == 2 and conf[C, C] == 1 and conf.sum() == 4


def test_relations_on_boxes_match_predict_on_its_own_detections(tiny_workdir, tiny):
    """The diagnostic's path (boxes given) and predict's path (boxes detected) give the same
    pair probabilities when the given boxes are predict's own first D detections."""
    import jax

    from mtgrasp_jax.data.sources import load_records
    from mtgrasp_jax.inference import Predictor, make_relation_fn
    from mtgrasp_jax.labels import MIRROR_INDEX
    from mtgrasp_jax.runtime.prediction import relation_labels

    pred = Predictor.from_workdir(tiny_workdir)
    d = pred.config.model.relation.max_objects
    rec = load_records(tiny, "test")[0]
    image = rec.load_image()
    canvas, size, scale = pred.prepare(image)
    out = jax.device_get(pred.predict_fn(pred.variables, canvas[None], size[None]))
    boxes = out["boxes"][:, :d]
    probs = np.asarray(make_relation_fn(pred.model)(pred.variables, canvas[None], size[None],
                                                    boxes, np.ones((1, d), bool)))
    np.testing.assert_allclose(probs, out["relations"], atol=1e-5)

    # The host wrapper: original pixels in, mirrored labels out (NONE on the diagonal).
    rel = pred.relations_on_boxes(image, boxes[0] / scale)
    assert rel.shape == (d, d)
    np.testing.assert_array_equal(rel, relation_labels(out["relations"][0]))
    rg = pred.relations_on_boxes(image, rec.boxes[:d])
    assert np.all(np.diag(rg) == NONE)
    np.testing.assert_array_equal(rg.T, np.asarray(MIRROR_INDEX)[rg])
