"""Data flows files -> data -> model -> inference -> runtime -> sim: no module outside
``mtgrasp_jax.sim`` imports it, and ``sim`` imports nothing of the model, training or
inference code (it runs an exported model through ``runtime.exported``)."""

from test_import_graph import import_graph


def test_nothing_upstream_imports_sim():
    graph = import_graph()
    assert "mtgrasp_jax.sim.benchmark" in graph
    for mod, deps in graph.items():
        if not mod.startswith("mtgrasp_jax.sim"):
            assert not [d for d in deps if d.startswith("mtgrasp_jax.sim")], mod


def test_sim_uses_no_model_code():
    banned = ("mtgrasp_jax.model", "mtgrasp_jax.training", "mtgrasp_jax.inference",
              "mtgrasp_jax.export", "mtgrasp_jax.onnx")
    for mod, deps in import_graph().items():
        if mod.startswith("mtgrasp_jax.sim"):
            assert not [d for d in deps if d.startswith(banned)], mod
