"""``python -m mtgrasp_jax.onnx_export --ckpt DIR --out FOLDER [--step N] [--verify]``: the ONNX
export's command line and its public names, kept at this path; the code is the package
``mtgrasp_jax.onnx`` and the graphs and the steps between them are in ``docs/onnx.md``."""

from mtgrasp_jax.onnx import (
    FORMAT,
    IR_VERSION,
    MODEL_NAMES,
    OPSET,
    build_backbone_rpn,
    build_dedup_head,
    build_models,
    build_object_grasp_heads,
    build_relation_head,
    compare_with_onnxruntime,
    export_onnx,
    export_workdir,
    jax_reference,
    main,
    max_relative_difference,
    metadata,
    model_names,
    onnxruntime_session,
    random_feeds,
    relation_input_names,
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

if __name__ == "__main__":
    from mtgrasp_jax.export import exit_status

    exit_status(main())
