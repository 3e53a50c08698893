"""Import MuJoCo and open an offscreen renderer, with one clear sentence when either fails.

Headless rendering needs an OpenGL library: ``apt-get install -y libosmesa6`` and
``MUJOCO_GL=osmesa`` (software, any machine) or ``MUJOCO_GL=egl`` (a GPU driver). When
``MUJOCO_GL`` is unset and there is no display, this module sets it to ``osmesa`` before MuJoCo
is first imported.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes.util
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
_FAILURE: str | None = None   # why it could not be opened (a process tries once)
CONTEXT_SIZE = (480, 640)   # (H, W): the largest image a renderer may make


def _free_context() -> None:
    global _CONTEXT
    if _CONTEXT is not None:
        with contextlib.suppress(Exception):
            _CONTEXT.free()
        _CONTEXT = None


def _library() -> tuple[str | None, bool]:
    """(the GL library ``MUJOCO_GL`` asks for, e.g. ``"libOSMesa"``, or None for another
    backend; whether ``ctypes`` finds it installed)."""
    name = {"osmesa": "OSMesa", "egl": "EGL"}.get(os.environ.get("MUJOCO_GL", "").lower())
    if name is None:
        return None, True
    return f"lib{name}", ctypes.util.find_library(name) is not None


def _open(mj, width: int, height: int):
    """A current ``mujoco.GLContext(width, height)``. A context whose constructor fails is left
    with nothing for mujoco's destructor to free (its ``__del__`` would otherwise print a
    traceback about a missing attribute after our one-line error)."""
    cls = mj.GLContext
    if not isinstance(cls, type):           # a factory function: nothing to guard
        ctx = cls(width, height)
        ctx.make_current()
        return ctx
    ctx = cls.__new__(cls)
    ctx._context = None
    try:
        ctx.__init__(width, height)
        ctx.make_current()
    except BaseException:
        with contextlib.suppress(Exception):
            ctx.free()
        ctx._context = None
        raise
    return ctx


def gl_problem() -> str | None:
    """None when this process can render offscreen (the context is opened if need be), else
    the one-sentence reason (the :class:`SimUnavailable` message)."""
    try:
        gl_context()
    except SimUnavailable as e:
        return str(e)
    return None


def gl_context():
    """The process's offscreen GL context, made current (opened on first use, freed at exit);
    :class:`SimUnavailable` when it cannot be opened (the process then does not try again). One
    context serves every model: a new scene then only needs its own ``MjrContext`` (about 30 ms
    instead of 300 ms)."""
    global _CONTEXT, _FAILURE
    mj = mujoco()
    if _CONTEXT is None:
        if _FAILURE is not None:
            raise SimUnavailable(_FAILURE)
        try:
            ctx = _open(mj, CONTEXT_SIZE[1], CONTEXT_SIZE[0])
        except Exception as e:   # ImportError, OSError, mujoco.FatalError, RuntimeError ...
            text = str(e).strip()
            lib, found = _library()
            first = text.splitlines()[0] if text else type(e).__name__
            what = (first if lib is None else f"{lib} not found" if not found
                    else f"{lib}: {first}")
            _FAILURE = (f"cannot open an offscreen OpenGL context (MUJOCO_GL="
                        f"{os.environ.get('MUJOCO_GL', '')!r}: {what}): {INSTALL_HINT}")
            raise SimUnavailable(_FAILURE) from None
        _CONTEXT = ctx
        atexit.register(_free_context)
    _CONTEXT.make_current()
    return _CONTEXT
