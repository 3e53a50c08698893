"""One process of the tests' multi-process training runs (tests/training/test_distributed.py).

    python distributed_worker.py ROOT WORKDIR STEPS RECORD [--crash-after K]
        [--coordinator HOST:PORT --num-processes N --process-id I]

Trains the tiny config (``tests/tiny_setup.py``, checkpoints every 2 steps) for STEPS steps on
the scenes at ROOT into WORKDIR, and writes RECORD.p<I>.json: the ``index`` rows of every batch
this process fed (one list per step). ``--crash-after K`` ends the process without any cleanup
after step K (as a kill would; exit status 75) once the record is written. The JAX compilation
cache of the test run (``tests/conftest.py``) is used when its variable is set.
"""

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # tests/: tiny_setup

CRASHED = 75


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("root")
    p.add_argument("workdir")
    p.add_argument("steps", type=int)
    p.add_argument("record")
    p.add_argument("--crash-after", type=int, default=None)
    p.add_argument("--coordinator")
    p.add_argument("--num-processes", type=int)
    p.add_argument("--process-id", type=int)
    args = p.parse_args()

    import jax

    cache = os.environ.get("MTGRASP_TEST_JAX_CACHE") or os.environ.get(
        "MTGRASP_TEST_JAX_CACHE_RUN")
    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    from tiny_setup import tiny_config

    from mtgrasp_jax import distributed
    from mtgrasp_jax.training import loop

    distributed.start(False, args.coordinator, args.num_processes, args.process_id)
    config = tiny_config(args.root)
    config.train.num_steps = args.steps
    fed = []
    real = loop.shard_batch

    def recorded(batch, mesh):
        fed.append(batch["index"].tolist())
        return real(batch, mesh)

    loop.shard_batch = recorded
    record = Path(f"{args.record}.p{jax.process_index()}.json")
    try:
        loop.train(config, args.workdir, crash_after_step=args.crash_after)
    except RuntimeError as e:
        if "simulated crash" not in str(e):
            raise
        record.write_text(json.dumps(fed))
        sys.stderr.flush()
        os._exit(CRASHED)
    record.write_text(json.dumps(fed))


if __name__ == "__main__":
    main()
