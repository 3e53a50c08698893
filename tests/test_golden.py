"""The tiny shipped configs compute what they computed when their golden files were captured
(``tests/golden/golden.py``): parameter tree, initial and trained parameters, offline and online
train-step metrics, ``predict`` on a fixed image and the ONNX graphs in onnxruntime.

On the platform the files were made on (same CPU model and flags, same jax/jaxlib) every value
must be bit-identical; elsewhere XLA:CPU may round differently, so values must agree to a
relative 1e-4 of their scale and the parameter tree exactly.
"""

import numpy as np
import pytest
from golden.golden import GOLDEN_CONFIGS, compute, golden_path, platform_fingerprint

REL_TOL = 1e-4


@pytest.mark.parametrize("name", GOLDEN_CONFIGS)
def test_golden_outputs(name, tiny_root):
    want = dict(np.load(golden_path(name)))
    exact = str(want.pop("platform")) == platform_fingerprint()
    got = compute(name, tiny_root)
    assert sorted(got) == sorted(want), "the set of outputs changed"
    for key in sorted(want):
        g, w = got[key], want[key]
        assert g.shape == w.shape and g.dtype == w.dtype, f"{key}: {g.shape} {g.dtype} != " \
                                                          f"{w.shape} {w.dtype}"
        if key.endswith(("/tree", "metric_names")):
            assert np.array_equal(g, w), f"{key} changed"
        elif key.endswith("/sha256"):
            if exact:
                changed = [t for t, a, b in zip(want[key.replace("sha256", "tree")], g, w,
                                                strict=True) if a != b]
                assert not changed, f"{key}: {len(changed)} leaves differ, first {changed[:3]}"
        elif exact:
            assert np.array_equal(g, w, equal_nan=True), \
                f"{key} not bit-identical: max diff {np.max(np.abs(g.astype(float) - w)):.3g}"
        elif w.dtype.kind == "f":
            scale = max(float(np.max(np.abs(w))), 1e-6) if w.size else 1.0
            err = float(np.max(np.abs(g - w))) / scale if w.size else 0.0
            assert err < REL_TOL, f"{key}: relative difference {err:.3g}"
        else:
            assert np.array_equal(g, w), f"{key} changed"
