"""One process of the tests' multi-process training runs (tests/training/test_distributed.py).

    python distributed_worker.py ROOT WORKDIR STEPS RECORD [--crash-after K]
        [--checkpoint-every C] [--coordinator HOST:PORT --num-processes N --process-id I]

Trains the tiny config (``tests/tiny_setup.py``; a checkpoint every C = 2 steps) for STEPS steps on
the scenes at ROOT into WORKDIR, and writes RECORD.p<I>.json: ``rows``, the ``index`` rows of
every batch this process fed (one list per step), and ``devices``, the number of devices each
global batch was sharded over. ``--crash-after K`` ends the process without any cleanup
after step K (as a kill would; exit status 75) once the record is written.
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
    p.add_argument("--checkpoint-every", type=int, default=2)
    p.add_argument("--coordinator")
    p.add_argument("--num-processes", type=int)
    p.add_argument("--process-id", type=int)
    args = p.parse_args()

    import jax
    from tiny_setup import tiny_config

    from mtgrasp_jax import distributed
    from mtgrasp_jax.training import loop

    distributed.start(False, args.coordinator, args.num_processes, args.process_id)
    config = tiny_config(args.root)
    config.train.num_steps = args.steps
    config.train.checkpoint_every = args.checkpoint_every
    fed = dict(rows=[], devices=[])
    real = loop.shard_batch

    def recorded(batch, mesh):
        fed["rows"].append(batch["index"].tolist())
        out = real(batch, mesh)
        fed["devices"].append(len(out["image"].sharding.device_set))
        return out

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
