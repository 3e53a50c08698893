"""A 2-device CPU mesh runs the same step and gives the same loss as one device."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _losses(cfg, devices):
    """Two train steps of the tiny config on a mesh of ``devices`` from the seeded init, on
    its first batch -> (losses, number of devices the batch is sharded over)."""

    from mtgrasp_jax.data.sources import load_records
    from mtgrasp_jax.training.loop import make_train_iterator
    from mtgrasp_jax.training.step import (
        build_model,
        init_state,
        make_mesh,
        make_train_step,
        place_state,
        shard_batch,
    )

    model = build_model(cfg)
    batch = next(make_train_iterator(cfg, load_records(cfg, "trainval")))
    state, tx = init_state(cfg, model)
    mesh = make_mesh(devices)
    state = place_state(state, mesh)
    step = make_train_step(cfg, model, tx, mesh)
    losses = []
    for _ in range(2):
        state, m = step(state, shard_batch(batch, mesh))
        losses.append(float(m["loss"]))
    return losses, len(shard_batch(batch, mesh)["image"].sharding.device_set)


def test_two_device_mesh_matches_one_device(tiny_root):
    # The 2-device run needs a process started with two host devices; the 1-device run is
    # this process's (its compile is the one the other tests share through the cache).
    import jax
    from tiny_setup import tiny_config

    script = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(REPO / 'tests')!r})
        sys.path.insert(0, {str(REPO / 'tests' / 'training')!r})
        import jax
        from tiny_setup import tiny_config
        from test_data_parallel import _losses
        assert len(jax.devices()) == 2, jax.devices()
        losses, n = _losses(tiny_config({str(tiny_root)!r}), jax.devices())
        print("RESULT" + json.dumps(dict(losses=losses, sharding=n)))
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=env, cwd=REPO, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT")][0]
    two = json.loads(line[len("RESULT"):])
    one, n_one = _losses(tiny_config(tiny_root), jax.devices()[:1])
    assert two["sharding"] == 2 and n_one == 1
    for a, b in zip(one, two["losses"], strict=True):
        assert abs(a - b) <= 1e-4 * max(1.0, abs(a)), (one, two)
