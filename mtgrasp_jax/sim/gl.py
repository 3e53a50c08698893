"""Import MuJoCo and open an offscreen renderer, with one clear sentence when either fails.

Headless rendering needs an OpenGL library: ``apt-get install -y libosmesa6`` and
``MUJOCO_GL=osmesa`` (software, any machine) or ``MUJOCO_GL=egl`` (a GPU driver). When
``MUJOCO_GL`` is unset and there is no display, this module sets it to ``osmesa`` before MuJoCo
is first imported.
"""

from __future__ import annotations

import atexit
import contextlib
import os

INSTALL_HINT = ("install the simulator with `pip install -e '.[sim]'`, and for headless "
                "rendering `apt-get install -y libosmesa6` with MUJOCO_GL=osmesa (docs/sim.md)")


class SimUnavailable(RuntimeError):
    """MuJoCo or its OpenGL library is missing; the message is one sentence saying what to do."""


def mujoco():
    """The ``mujoco`` module; :class:`SimUnavailable` when it is not installed."""
    if not os.environ.get("MUJOCO_GL") and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "osmesa"
    try:
        import mujoco as mj
    except ImportError as e:
        raise SimUnavailable(f"the simulator needs the mujoco package ({e}): {INSTALL_HINT}"
                             ) from None
    return mj


_CONTEXT = None      # the process's one offscreen GL context, shared by every renderer
CONTEXT_SIZE = (480, 640)   # (H, W): the largest image a renderer may make


def _free_context() -> None:
    global _CONTEXT
    if _CONTEXT is not None:
        with contextlib.suppress(Exception):
            _CONTEXT.free()
        _CONTEXT = None


def gl_context():
    """The process's offscreen GL context, made current (opened on first use, freed at exit);
    :class:`SimUnavailable` when it cannot be opened. One context serves every model: a new
    scene then only needs its own ``MjrContext`` (about 30 ms instead of 300 ms)."""
    global _CONTEXT
    mj = mujoco()
    if _CONTEXT is None:
        try:
            ctx = mj.GLContext(CONTEXT_SIZE[1], CONTEXT_SIZE[0])
            ctx.make_current()
        except Exception as e:   # ImportError, OSError, mujoco.FatalError, RuntimeError ...
            text = str(e).strip()
            first = text.splitlines()[0] if text else type(e).__name__
            raise SimUnavailable(
                f"cannot open an offscreen OpenGL context (MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL', '')!r}: {first}): {INSTALL_HINT}") from None
        _CONTEXT = ctx
        atexit.register(_free_context)
    _CONTEXT.make_current()
    return _CONTEXT
