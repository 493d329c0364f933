"""The OpenGL platform MuJoCo renders offscreen with.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported, and with
it unset picks GLFW, which needs a display. haul renders only offscreen, so
:func:`choose_gl` sets it (EGL, then OSMesa, whichever library this machine
has) before anything imports ``mujoco``; a value the user set is kept.
:func:`check_gl` opens one tiny context, so a recipe with video fails before
minutes of simulation rather than after.
"""

from __future__ import annotations

import ctypes.util
import logging
import os
import sys

from datagen.demos.errors import DemoError

log = logging.getLogger(__name__)

# MUJOCO_GL value -> the shared library it loads.
OFFSCREEN_BACKENDS = (("egl", "EGL"), ("osmesa", "OSMesa"))


class GLError(DemoError):
    """No offscreen OpenGL platform can be used."""


def choose_gl() -> str | None:
    """Set ``MUJOCO_GL`` to the first offscreen backend available, unless set.

    Returns the value in effect (None when no backend library exists; the
    error waits for :func:`check_gl`, as only rendering needs one)."""
    current = os.environ.get("MUJOCO_GL")
    if current:
        return current
    if "mujoco" in sys.modules:
        log.debug("mujoco was imported before MUJOCO_GL was chosen; it keeps its own backend")
        return None
    for backend, lib in OFFSCREEN_BACKENDS:
        if ctypes.util.find_library(lib):
            os.environ["MUJOCO_GL"] = backend
            return backend
    return None


def check_gl() -> None:
    """Open and free one 16x16 offscreen context, or raise :class:`GLError`."""
    choose_gl()
    import mujoco

    backend = os.environ.get("MUJOCO_GL", "")
    try:
        ctx = mujoco.GLContext(16, 16)
        ctx.make_current()
        ctx.free()
    except Exception as exc:  # each platform fails in its own exception type
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        libs = ", ".join(f"lib{lib}" for _, lib in OFFSCREEN_BACKENDS)
        raise GLError(
            f"cannot render offscreen with MUJOCO_GL={backend or 'unset (GLFW)'}: {first}; "
            f"install {libs} (Debian: libegl1 or libosmesa6) or set MUJOCO_GL=egl or osmesa "
            "before running haul") from None
