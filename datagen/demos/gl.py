"""The OpenGL platform MuJoCo renders offscreen with.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported, and with
it unset picks GLFW, which needs a display. haul renders only offscreen, so
:func:`choose_gl` sets it (EGL, then OSMesa, whichever library this machine
has), before anything imports ``mujoco`` where it can and otherwise by having
mujoco read it again; a value the user set is kept.
:func:`check_gl` opens one tiny context, so a recipe with video fails before
minutes of simulation rather than after.
"""

from __future__ import annotations

import ctypes.util
import logging
import os
import sys
import warnings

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
    for backend, lib in OFFSCREEN_BACKENDS:
        if ctypes.util.find_library(lib):
            os.environ["MUJOCO_GL"] = backend
            if "mujoco" in sys.modules:
                _reread_gl(backend)
            return backend
    return None


def _reread_gl(backend: str) -> None:
    """Have an imported mujoco pick its platform again, from ``MUJOCO_GL``.

    mujoco binds its context class when ``mujoco.rendering.classic.gl_context``
    is imported (GLFW with the variable unset), and ``mujoco.Renderer`` looks
    it up there for each new renderer; re-running that module rebinds it."""
    import importlib

    from mujoco.rendering.classic import gl_context

    importlib.reload(gl_context)
    log.debug("mujoco was imported before MUJOCO_GL was chosen; it now renders with %s",
              backend)


def check_gl() -> None:
    """Render one 16x16 image of an empty model, or raise :class:`GLError`."""
    choose_gl()
    import mujoco

    backend = os.environ.get("MUJOCO_GL", "")
    try:
        # GLFW without a display only warns when its context fails; the
        # renderer's own context is what raises.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 16, 16)
        r.close()
    except Exception as exc:  # each platform fails in its own exception type
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        if not backend:
            fix = ("set MUJOCO_GL=egl (or osmesa) before mujoco is imported"
                   if any(ctypes.util.find_library(lib) for _, lib in OFFSCREEN_BACKENDS)
                   else "install libegl1 or libosmesa6 (Debian names), then set MUJOCO_GL")
        else:
            fix = "try MUJOCO_GL=osmesa" if backend == "egl" else "try MUJOCO_GL=egl"
        raise GLError(f"cannot render offscreen with MUJOCO_GL={backend or 'unset (GLFW)'}: "
                      f"{first}; {fix}") from None
