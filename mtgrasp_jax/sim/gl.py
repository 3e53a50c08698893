"""Import MuJoCo and open an offscreen renderer, with one clear sentence when either fails.

Headless rendering needs an OpenGL library: ``apt-get install -y libosmesa6`` and
``MUJOCO_GL=osmesa`` (software, any machine) or ``MUJOCO_GL=egl`` (a GPU driver). When
``MUJOCO_GL`` is unset and there is no display, this module sets it to ``osmesa`` before MuJoCo
is first imported.
"""

from __future__ import annotations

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


def open_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer`` of ``model``; :class:`SimUnavailable` when no GL context opens."""
    mj = mujoco()
    try:
        return mj.Renderer(model, height=height, width=width)
    except Exception as e:   # ImportError, OSError, mujoco.FatalError, RuntimeError ...
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise SimUnavailable(
            f"cannot open an offscreen OpenGL context (MUJOCO_GL="
            f"{os.environ.get('MUJOCO_GL', '')!r}: {first}): {INSTALL_HINT}") from None
