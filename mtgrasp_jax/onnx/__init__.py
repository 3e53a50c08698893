"""The network's dense parts as ONNX graphs, built node by node from the Flax variables.

``docs/onnx.md`` is the reference: the graphs (what each takes and returns), how they are built,
and the host-side steps between them. The modules:

* ``graph``: the graph builder and the op helpers (convolutions, norms, ResNet blocks and
  stages, the stem's pool, the conv5 and "mlp" RoI heads, dense layers);
* ``pair_cues``: the relation head's pixel branch and region statistics;
* ``parts``: the per-part graphs (``build_backbone_rpn``, ``build_object_grasp_heads``,
  ``build_relation_head``, ``build_dedup_head``) and ``build_models``;
* ``verify``: the JAX reference of each graph, random inputs, onnxruntime, the comparison;
* ``export``: ``metadata.json``, writing a folder, the command line
  (``python -m mtgrasp_jax.onnx``, the same as ``python -m mtgrasp_jax.onnx_export``).
"""

from mtgrasp_jax.onnx.export import FORMAT, export_onnx, export_workdir, main, metadata
from mtgrasp_jax.onnx.graph import IR_VERSION, OPSET
from mtgrasp_jax.onnx.parts import (
    MODEL_NAMES,
    build_backbone_rpn,
    build_dedup_head,
    build_models,
    build_object_grasp_heads,
    build_relation_head,
    model_names,
    relation_input_names,
)
from mtgrasp_jax.onnx.verify import (
    compare_with_onnxruntime,
    jax_reference,
    max_relative_difference,
    onnxruntime_session,
    random_feeds,
)

__all__ = [
    "FORMAT",
    "IR_VERSION",
    "MODEL_NAMES",
    "OPSET",
    "build_backbone_rpn",
    "build_dedup_head",
    "build_models",
    "build_object_grasp_heads",
    "build_relation_head",
    "compare_with_onnxruntime",
    "export_onnx",
    "export_workdir",
    "jax_reference",
    "main",
    "max_relative_difference",
    "metadata",
    "model_names",
    "onnxruntime_session",
    "random_feeds",
    "relation_input_names",
]
