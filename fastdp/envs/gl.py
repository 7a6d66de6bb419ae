"""Choose MuJoCo's OpenGL backend when fastdp makes its first renderer, not at import.

MuJoCo picks its GL context class once, when `mujoco.gl_context` is imported (by `import mujoco`),
from `MUJOCO_GL`; unset, that is GLFW, which needs a display. fastdp imports mujoco long before it
renders, so `prepare_gl()` (called by the point-cloud wrapper before its first `mujoco.Renderer`)
sets `MUJOCO_GL` and, where mujoco has already read it, points `mujoco.gl_context.GLContext` at
the chosen backend's class; a context made after that is the chosen backend's. On Linux with
`MUJOCO_GL` unset we pick EGL (headless, GPU or Mesa's llvmpipe), then OSMesa (software); if
neither library loads, rendering cannot work and we say which packages to install.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib
import os
import platform
from collections.abc import Callable

from fastdp.errors import FastDPError

# backend -> (shared-library names to try, Debian/Ubuntu package that provides them)
_BACKENDS: dict[str, tuple[tuple[str, ...], str]] = {
    "egl": (("libEGL.so.1", "libEGL.so"), "libegl1"),
    "osmesa": (("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"), "libosmesa6"),
}

GL_HELP = (
    "no OpenGL backend for MuJoCo rendering could be loaded; install EGL "
    "(`sudo apt-get install libegl1 libgl1`) or OSMesa (`sudo apt-get install libosmesa6`), "
    "or set MUJOCO_GL to a working backend"
)


_PREPARED = False


def gl_error_message(exc: BaseException) -> str:
    """One line for a renderer that could not be created, saying what to do."""
    return f"{GL_HELP} ({type(exc).__name__}: {exc})"


def _can_load(names: tuple[str, ...]) -> bool:
    """True when one of the shared libraries `names` can be opened."""
    for name in names:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    base = names[0].split(".so")[0].removeprefix("lib")
    found = ctypes.util.find_library(base)
    if found:
        try:
            ctypes.CDLL(found)
            return True
        except OSError:
            pass
    return False


def configure_gl(can_load: Callable[[tuple[str, ...]], bool] = _can_load) -> str | None:
    """Set `MUJOCO_GL` (and `PYOPENGL_PLATFORM`) when unset on Linux; return the backend in use.

    Leaves a user's explicit `MUJOCO_GL` alone; off Linux, MuJoCo's own default is used.
    Raises FastDPError naming the system packages when neither EGL nor OSMesa can be loaded.
    """
    if platform.system() != "Linux":
        return os.environ.get("MUJOCO_GL")
    # Without a GPU, EGL renders with Mesa's llvmpipe, whose rasteriser threads compete with
    # fastdp's own worker processes; one thread each was faster on the 2-core machine (7.6 vs
    # 12.9 ms per 128x128 depth frame under load). Ignored by GPU drivers.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        return chosen
    for backend, (libraries, _package) in _BACKENDS.items():
        if can_load(libraries):
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
    raise FastDPError(GL_HELP)


def prepare_gl() -> None:
    """Before fastdp's first renderer: choose the backend and make mujoco's contexts use it.

    Raises FastDPError (naming the packages) when no backend can be loaded; runs once.
    """
    global _PREPARED
    if _PREPARED:
        return
    backend = configure_gl()
    if backend in _BACKENDS:
        from mujoco import gl_context

        # mujoco chose its context class when it was imported, maybe with MUJOCO_GL unset
        # (GLFW); the Renderer looks the class up on this module each time it makes a context
        try:
            chosen = importlib.import_module(f"mujoco.{backend}").GLContext
        except (ImportError, AttributeError) as exc:
            raise FastDPError(gl_error_message(exc)) from exc
        if gl_context.GLContext is not chosen:
            gl_context.GLContext = chosen
    _PREPARED = True
