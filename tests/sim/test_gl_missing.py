"""Without an offscreen OpenGL library: the simulator's commands say so in one line with nothing
after it (no traceback from mujoco's GLContext destructor), and the rendering tests skip with
one line (or fail with MTGRASP_REQUIRE_GL=1). The library is made to fail in a subprocess the
way a machine without libOSMesa fails: PyOpenGL's OSMesaCreateContextExt raises inside
mujoco's ``GLContext.__init__``. None of this renders, so it runs with or without GL."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

NO_OSMESA = """
import runpy, sys
from OpenGL import osmesa
from OpenGL.error import NullFunctionError

def missing(*args, **kwargs):
    raise NullFunctionError("Attempt to call an undefined function OSMesaCreateContextExt: the "
                            "library it belongs to was not found on this machine.")

osmesa.OSMesaCreateContextExt = missing
"""


def _run(code, *args, cwd, **env):
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", **env,
               PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "tests")]))
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("module, args", [
    ("mtgrasp_jax.sim.benchmark", ["--episodes", "1", "--scene-types", "familiar",
                                   "--no-progress", "--out", "out/b.json"]),
    ("mtgrasp_jax.sim.dataset", ["--out", "out/ds", "--num-train", "1", "--num-test", "1"]),
])
def test_sim_commands_without_gl_print_one_line_and_nothing_after(module, args, tmp_path):
    code = NO_OSMESA + f"sys.argv[0] = {module!r}\nrunpy.run_module({module!r}, " \
                       "run_name='__main__')\n"
    p = _run(code, *args, cwd=tmp_path)
    assert p.returncode == 1, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr                      # no "Exception ignored in ..."
    assert lines[0].startswith("error: cannot open an offscreen OpenGL context "
                               "(MUJOCO_GL='osmesa': libOSMesa")
    assert "apt-get install -y libosmesa6" in lines[0]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


@pytest.mark.parametrize("require", ["0", "1"])
def test_rendering_tests_skip_in_one_line_or_fail_when_gl_is_required(require, tmp_path):
    code = NO_OSMESA + ("import pytest\nsys.exit(pytest.main(['-p', 'no:xdist', '-p', "
                        "'no:cacheprovider', '-rs', sys.argv[1]]))\n")
    test = REPO / "tests" / "sim" / "test_scenes.py"
    p = _run(code, f"{test}::test_scene_types", cwd=REPO, MTGRASP_REQUIRE_GL=require)
    out = p.stdout + p.stderr
    if require == "0":
        assert p.returncode == 0, out
        assert "1 skipped" in out
        skipped = [ln for ln in out.splitlines() if ln.startswith("SKIPPED")]
        assert len(skipped) == 1, out
        assert "libOSMesa" in skipped[0] and "apt-get install -y libosmesa6" in skipped[0]
    else:
        assert p.returncode == 1, out
        assert "1 error" in out and "MTGRASP_REQUIRE_GL=1" in out
