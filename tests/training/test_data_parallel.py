"""A 2-device CPU mesh runs the same step and gives the same loss as one device."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_two_device_mesh_matches_one_device(tiny_root):
    script = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(REPO / 'tests')!r})
        import jax, numpy as np
        from tiny_setup import tiny_config
        from mtgrasp_jax.data.sources import load_records
        from mtgrasp_jax.training.loop import make_train_iterator
        from mtgrasp_jax.training.step import (build_model, init_state, make_mesh,
                                               make_train_step, place_state, shard_batch)
        assert len(jax.devices()) == 2, jax.devices()
        cfg = tiny_config({str(tiny_root)!r})
        model = build_model(cfg)
        batch = next(make_train_iterator(cfg, load_records(cfg, "trainval")))
        out = {{}}
        for n in (1, 2):
            state, tx = init_state(cfg, model)
            mesh = make_mesh(jax.devices()[:n])
            state = place_state(state, mesh)
            step = make_train_step(cfg, model, tx, mesh)
            losses = []
            for _ in range(2):
                state, m = step(state, shard_batch(batch, mesh))
                losses.append(float(m["loss"]))
            out[n] = losses
            out[f"sharding{{n}}"] = len(shard_batch(batch, mesh)["image"].sharding.device_set)
        print("RESULT" + json.dumps(out))
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=env, cwd=REPO, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT")][0]
    out = json.loads(line[len("RESULT"):])
    assert out["sharding2"] == 2 and out["sharding1"] == 1
    for a, b in zip(out["1"], out["2"], strict=True):
        assert abs(a - b) <= 1e-4 * max(1.0, abs(a)), out
