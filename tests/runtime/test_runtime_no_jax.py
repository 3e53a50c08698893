"""Nothing under mtgrasp_jax.runtime imports JAX or Flax (a robot process runs without them)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = """
import importlib, pkgutil, sys
import mtgrasp_jax.runtime as rt
names = [m.name for m in pkgutil.walk_packages(rt.__path__, rt.__name__ + '.')]
for name in names:
    importlib.import_module(name)
bad = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax'))
assert not bad, bad
assert 'mtgrasp_jax.model' not in sys.modules
print(len(names))
"""


def test_runtime_imports_without_jax():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip()) >= 7  # every module was found and imported
