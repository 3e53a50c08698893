"""The ONNX op helpers (``mtgrasp_jax/onnx/graph.py``) against their JAX counterparts, on
their own: the stem's max pool (both modes, odd / even / tiny sizes) and the graph builder's
unique names."""

import jax.numpy as jnp
import numpy as np
import onnx
import pytest

from mtgrasp_jax.layers.resnet import max_pool_3x3_s2
from mtgrasp_jax.onnx import graph as og
from mtgrasp_jax.onnx.verify import onnxruntime_session


@pytest.mark.parametrize("mode", ["pytorch", "caffe"])
@pytest.mark.parametrize("hw", [(9, 12), (10, 7), (2, 3)])
def test_max_pool_pad_inf_matches_jax(mode, hw):
    x = np.random.default_rng(4).normal(0, 1, (2, *hw, 3)).astype(np.float32)
    g = og.Graph("pool")
    y = og.max_pool_3x3_s2(g, og.nhwc_to_nchw(g, "x", "nchw"), hw[0], hw[1], mode, "pool")
    out = og.nchw_to_nhwc(g, y, "y")
    want = np.asarray(max_pool_3x3_s2(jnp.asarray(x), mode))
    proto = g.model([og.value_info("x", x.shape)], [og.value_info(out, want.shape)])
    onnx.checker.check_model(proto, full_check=True)
    (got,) = onnxruntime_session(proto).run(None, {"x": x})
    np.testing.assert_array_equal(got, want)


def test_graph_names_are_unique():
    g = og.Graph("names")
    assert [g.uniq("a"), g.uniq("a"), g.uniq("a"), g.uniq("b")] == ["a", "a_1", "a_2", "b"]
    c = g.const(1.0, "a")
    assert c == "a_3" and [t.name for t in g.inits] == ["a_3"]
