"""A 2-device CPU mesh runs the same step and gives the same loss as one device."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_two_device_mesh_matches_one_device(tiny_root):
    # The 2-device run needs a process started with two host devices; the 1-device run is
    # this process's (its compile is the one the other tests share through the cache).
    import jax
    from tiny_setup import tiny_config, two_train_step_losses

    script = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(REPO / 'tests')!r})
        import jax
        from tiny_setup import tiny_config, two_train_step_losses
        assert len(jax.devices()) == 2, jax.devices()
        losses, n = two_train_step_losses(tiny_config({str(tiny_root)!r}), jax.devices())
        print("RESULT" + json.dumps(dict(losses=losses, sharding=n)))
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=env, cwd=REPO, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT")][0]
    two = json.loads(line[len("RESULT"):])
    one, n_one = two_train_step_losses(tiny_config(tiny_root), jax.devices()[:1])
    assert two["sharding"] == 2 and n_one == 1
    for a, b in zip(one, two["losses"], strict=True):
        assert abs(a - b) <= 1e-4 * max(1.0, abs(a)), (one, two)
