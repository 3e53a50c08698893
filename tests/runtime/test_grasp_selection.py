import numpy as np

from mtgrasp_jax.runtime.grasp_selection import select_grasps


def _g(cx, cy):
    return [cx, cy, 20.0, 10.0, 0.0]


def test_hand_made_candidates():
    boxes = np.array([[0, 0, 100, 100], [200, 200, 240, 260], [0, 0, 10, 10.0]])
    # object 0, centre (50, 50): candidates in score order b, a, c, d; d is the closest but 4th.
    g0 = [_g(60, 50), _g(80, 80), _g(53, 50), _g(50, 50)]
    s0 = [0.8, 0.9, 0.7, 0.6]
    # object 1, centre (220, 230): the closest candidate is invalid (padding), next one wins
    g1 = [_g(220, 230), _g(225, 230), _g(300, 300), _g(230, 250)]
    s1 = [0.95, 0.5, 0.9, 0.1]
    # object 2: no valid candidate
    g2 = [_g(5, 5)] * 4
    s2 = [0.9, 0.8, 0.7, 0.6]
    valid = np.array([[1, 1, 1, 1], [0, 1, 1, 1], [0, 0, 0, 0]], bool)
    idx, chosen = select_grasps(np.array([g0, g1, g2]), np.array([s0, s1, s2]), boxes,
                                top_n=3, valid=valid)
    assert idx.tolist() == [2, 1, -1]
    np.testing.assert_allclose(chosen[0], _g(53, 50))
    np.testing.assert_allclose(chosen[1], _g(225, 230))
    assert np.all(np.isnan(chosen[2]))
    # top_n=1 is "highest score"; top_n=4 lets the 4th (closest) compete
    idx1, _ = select_grasps(np.array([g0]), np.array([s0]), boxes[:1], top_n=1)
    idx4, _ = select_grasps(np.array([g0]), np.array([s0]), boxes[:1], top_n=4)
    assert idx1.tolist() == [1] and idx4.tolist() == [3]


def _brute(grasps, scores, boxes, top_n, valid):
    out = []
    for i in range(len(boxes)):
        cands = [k for k in range(scores.shape[1]) if valid[i, k]]
        cands = sorted(cands, key=lambda k: (-scores[i, k], k))[:top_n]
        if not cands:
            out.append(-1)
            continue
        c = ((boxes[i, 0] + boxes[i, 2]) / 2, (boxes[i, 1] + boxes[i, 3]) / 2)
        out.append(min(cands, key=lambda k: np.hypot(grasps[i, k, 0] - c[0],
                                                     grasps[i, k, 1] - c[1])))
    return out


def test_matches_a_loop_on_random_data():
    rng = np.random.default_rng(0)
    n, k = 30, 7
    xy = rng.uniform(0, 100, (n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(5, 50, (n, 2))], axis=1)
    grasps = np.concatenate([rng.uniform(0, 150, (n, k, 2)), rng.uniform(1, 30, (n, k, 2)),
                             rng.uniform(-90, 90, (n, k, 1))], axis=-1)
    scores = rng.uniform(size=(n, k))
    valid = rng.uniform(size=(n, k)) > 0.3
    for top_n in (1, 3, 10):
        idx, chosen = select_grasps(grasps, scores, boxes, top_n=top_n, valid=valid)
        assert idx.tolist() == _brute(grasps, scores, boxes, top_n, valid)
        ok = idx >= 0
        np.testing.assert_array_equal(chosen[ok], grasps[np.flatnonzero(ok), idx[ok]])


def test_detection_grasps_have_no_row_for_an_object_without_a_candidate():
    """select_detection_grasps: one finite row per detection with a usable candidate (valid,
    finite score and numbers), none for the others; Detections.has_grasp is the same mask."""
    from mtgrasp_jax.runtime.detections import Detections
    from mtgrasp_jax.runtime.grasp_selection import select_detection_grasps

    rng = np.random.default_rng(1)
    n, k = 12, 4
    xy = rng.uniform(0, 100, (n, 2))
    boxes = np.concatenate([xy, xy + 20], axis=1)
    grasps = np.concatenate([xy[:, None] + rng.uniform(0, 20, (n, k, 2)),
                             np.full((n, k, 2), 8.0), np.zeros((n, k, 1))], axis=-1)
    scores = rng.uniform(size=(n, k))
    valid = np.ones((n, k), bool)
    valid[2] = False                       # padding only
    scores[5] = np.nan                     # no finite score
    grasps[7, :, 0] = np.nan               # no finite rectangle
    valid[9, 1:] = False                   # one real candidate
    det = Detections(boxes=boxes, classes=np.ones(n, int), scores=np.ones(n), grasps=grasps,
                     grasp_scores=scores, relation_probs=np.zeros((n, n, 3)), grasp_valid=valid)
    expected = [i for i in range(n) if i not in (2, 5, 7)]
    assert np.flatnonzero(det.has_grasp()).tolist() == expected
    sel = select_detection_grasps(det)
    assert sel.owner.tolist() == expected and np.all(np.isfinite(sel.grasps))
    ok = valid & np.isfinite(scores) & np.isfinite(grasps).all(-1)
    brute = _brute(grasps, np.where(ok, scores, -np.inf), boxes, 3, ok)
    assert sel.index.tolist() == [brute[i] for i in expected]
    np.testing.assert_array_equal(sel.grasps, grasps[sel.owner, sel.index])
    assert sel.index[expected.index(9)] == 0
