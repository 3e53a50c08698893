"""``python -m mtgrasp_jax.onnx --ckpt DIR --out FOLDER [--step N] [--verify]``."""

import sys

from mtgrasp_jax.onnx.export import main

sys.exit(main())
