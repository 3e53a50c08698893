"""The simulator's tests that render (marked ``@pytest.mark.gl``) need an offscreen OpenGL
library (docs/sim.md). Without one they are skipped with one line saying which library is
missing and how to install it, unless ``MTGRASP_REQUIRE_GL=1`` (``.ci/run`` sets it), which
makes them fail instead. The other simulator tests (physics, relations, the command lines'
argument checks, the pictures) run without GL."""

import os

import pytest

REQUIRE_GL = "MTGRASP_REQUIRE_GL"


def pytest_configure(config):
    config.addinivalue_line("markers", "gl: the test renders offscreen (needs an OpenGL library)")


def pytest_runtest_setup(item):
    if item.get_closest_marker("gl") is None:
        return
    from mtgrasp_jax.sim.gl import gl_problem

    problem = gl_problem()            # opens this process's context once; None when it works
    if problem is None:
        return
    if os.environ.get(REQUIRE_GL) == "1":
        pytest.fail(f"{REQUIRE_GL}=1 and {problem}", pytrace=False)
    pytest.skip(f"rendering tests skipped: {problem} ({REQUIRE_GL}=1 makes this a failure)")
