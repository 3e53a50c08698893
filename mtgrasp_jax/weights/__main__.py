"""``python -m mtgrasp_jax.weights ...`` (see :mod:`mtgrasp_jax.weights.cli`)."""

import sys

from mtgrasp_jax.weights.cli import main

sys.exit(main())
