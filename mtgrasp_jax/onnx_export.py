"""``python -m mtgrasp_jax.onnx_export --ckpt DIR --out FOLDER [--step N] [--verify]``: the ONNX
export's command line and its public names, kept at this path; the code is the package
``mtgrasp_jax.onnx`` and the graphs and the steps between them are in ``docs/onnx.md``."""

from mtgrasp_jax.onnx import *  # noqa: F403  (the package's public names, kept importable here)
from mtgrasp_jax.onnx import (
    __all__,  # noqa: F401
    main,
)

if __name__ == "__main__":
    from mtgrasp_jax.export import exit_status

    exit_status(main())
