"""Train the multi-task network.

    python train.py --config=configs/synthetic.py --workdir=runs/synthetic
    python train.py --config=configs/vmrd.py --config.data.root=/data/VMRD --workdir=runs/vmrd

Dotted overrides work on every config field (--config.train.lr=0.002). Rerunning on an
existing workdir resumes from its latest checkpoint.
"""

import sys

from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", "configs/synthetic.py", "Experiment config.")
_WORKDIR = flags.DEFINE_string("workdir", "runs/synthetic", "Checkpoints, logs and config.")


def main(argv):
    del argv
    logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO
    from mtgrasp_jax.data.sources import DataRootError
    from mtgrasp_jax.training.loop import NonFiniteLossError, train

    try:
        train(_CONFIG.value, _WORKDIR.value)
    except DataRootError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except NonFiniteLossError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(3)


if __name__ == "__main__":
    app.run(main)
