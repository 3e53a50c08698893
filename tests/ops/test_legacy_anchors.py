"""py-faster-rcnn anchors (``ops/anchors.rpn_anchors_py_faster_rcnn``) against a loop
transcription of the authors' ``rpn/generate_anchors.py`` + ``proposal_layer._generate_anchors``,
the sizes listed in the authors' facts, and hand-worked anchors."""

import numpy as np

from mtgrasp_jax.ops import anchors

RATIOS = (0.33, 0.5, 1, 2, 3)
SCALES = (8, 16, 32)


def _whctrs(a):
    w, h = a[2] - a[0] + 1, a[3] - a[1] + 1
    return w, h, a[0] + 0.5 * (w - 1), a[1] + 0.5 * (h - 1)


def _mkanchor(w, h, xc, yc):
    return [xc - 0.5 * (w - 1), yc - 0.5 * (h - 1), xc + 0.5 * (w - 1), yc + 0.5 * (h - 1)]


def _generate_anchors_loop(base_size=16, ratios=RATIOS, scales=SCALES):
    """generate_anchors, one window at a time: ratio enumeration then scale enumeration."""
    base = [0.0, 0.0, base_size - 1.0, base_size - 1.0]
    w, h, xc, yc = _whctrs(base)
    out = []
    for r in ratios:
        ws = np.round(np.sqrt(w * h / r))
        hs = np.round(ws * r)
        ra = _mkanchor(ws, hs, xc, yc)
        rw, rh, rxc, ryc = _whctrs(ra)
        for s in scales:
            out.append(_mkanchor(rw * s, rh * s, rxc, ryc))
    return np.array(out, np.float64)


def _shifted_loop(feat_h, feat_w, stride, base):
    """proposal_layer: anchors[(y * W + x) * A + a] = base[a] + (stride x, stride y) * 2."""
    out = []
    for y in range(feat_h):
        for x in range(feat_w):
            for a in range(len(base)):
                out.append(base[a] + np.array([stride * x, stride * y] * 2, np.float64))
    return np.array(out)


def test_base_anchors_match_the_loop_transcription():
    for ratios, scales, base_size in [(RATIOS, SCALES, 16), ((0.5, 1, 2), (8, 16, 32), 16),
                                      ((0.25, 0.7, 1.3), (2, 5), 12)]:
        got = anchors.base_anchors_py_faster_rcnn(base_size, scales, ratios)
        want = _generate_anchors_loop(base_size, ratios, scales)
        assert got.dtype == np.float32 and got.shape == want.shape
        np.testing.assert_array_equal(got, want)


def test_plus_one_sizes_are_the_authors():
    # network_facts.md section 3, (w x h) "+1" sizes, ratio-major then scale.
    want = [(224, 72), (448, 144), (896, 288), (184, 96), (368, 192), (736, 384),
            (128, 128), (256, 256), (512, 512), (88, 176), (176, 352), (352, 704),
            (72, 216), (144, 432), (288, 864)]
    a = anchors.base_anchors_py_faster_rcnn()
    got = list(zip((a[:, 2] - a[:, 0] + 1).tolist(), (a[:, 3] - a[:, 1] + 1).tolist(),
                   strict=True))
    assert got == want
    # every centre is (7.5, 7.5)
    np.testing.assert_array_equal((a[:, 0] + a[:, 2]) / 2, 7.5)
    np.testing.assert_array_equal((a[:, 1] + a[:, 3]) / 2, 7.5)


def test_hand_worked_anchors():
    # ratio 0.5: ws = round(sqrt(256 / 0.5)) = round(22.63) = 23, hs = round(11.5) = 12 (numpy:
    # half to even) -> scale 8: 184 x 96, corners 7.5 -+ 91.5 and 7.5 -+ 47.5.
    # ratio 1, scale 8 (a = 2 * 3 + 0 = 6): 128 x 128 at cell (0, 0): 7.5 -+ 63.5 -> [-56, 71].
    # ratio 0.33, scale 8 (a = 0) at cell (y 1, x 2): 224 x 72, centre (32 + 7.5, 16 + 7.5):
    # x 39.5 -+ 111.5 = [-72, 151], y 23.5 -+ 35.5 = [-12, 59].
    base = anchors.base_anchors_py_faster_rcnn()
    np.testing.assert_array_equal(base[3], [-84, -40, 99, 55])
    a = anchors.rpn_anchors_py_faster_rcnn(3, 4)
    np.testing.assert_array_equal(a[(0 * 4 + 0) * 15 + 6], [-56, -56, 71, 71])
    np.testing.assert_array_equal(a[(1 * 4 + 2) * 15 + 0], [-72, -12, 151, 59])


def test_shifted_anchors_match_the_loop_and_rpn_anchors_order():
    feat_h, feat_w = 5, 7
    got = anchors.rpn_anchors_py_faster_rcnn(feat_h, feat_w)
    want = _shifted_loop(feat_h, feat_w, 16, _generate_anchors_loop())
    assert got.shape == (feat_h * feat_w * 15, 4) and got.dtype == np.float32
    np.testing.assert_array_equal(got, want)
    # Same (y, x, a) order as ops/anchors.rpn_anchors: the same cell's centre (py-faster-rcnn's
    # 16 x + 7.5 vs the continuous 16 x + 8) and the same ratio per row.
    cont = anchors.rpn_anchors(feat_h, feat_w)
    # (rpn_anchors' float32 corners put its centres within 1e-5 of 16 x + 8.)
    np.testing.assert_allclose((got[:, 0] + got[:, 2]) / 2 + 0.5, (cont[:, 0] + cont[:, 2]) / 2,
                               atol=1e-4)
    np.testing.assert_allclose((got[:, 1] + got[:, 3]) / 2 + 0.5, (cont[:, 1] + cont[:, 3]) / 2,
                               atol=1e-4)
    legacy_ratio = (got[:, 3] - got[:, 1] + 1) / (got[:, 2] - got[:, 0] + 1)
    cont_ratio = (cont[:, 3] - cont[:, 1]) / (cont[:, 2] - cont[:, 0])
    np.testing.assert_allclose(legacy_ratio, cont_ratio, rtol=0.1)
    assert np.all(np.diff(np.log(cont_ratio.reshape(-1, 5, 3)[:, :, 0]), axis=1) > 0)
    # other strides and base sizes
    got = anchors.rpn_anchors_py_faster_rcnn(2, 3, stride=8, base_size=8, scales=(2, 4),
                                             ratios=(0.5, 1))
    np.testing.assert_array_equal(got, _shifted_loop(2, 3, 8, _generate_anchors_loop(
        8, (0.5, 1), (2, 4))))
