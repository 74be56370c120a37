"""The OpenGL backend of MuJoCo's renderer, chosen before mujoco is first imported.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is imported, and defaults to GLFW, which
needs a display. On a Linux machine without ``DISPLAY`` and ``WAYLAND_DISPLAY``, and with
``MUJOCO_GL`` unset, :func:`select_backend` (run by ``import fbmpc_gym``) sets ``MUJOCO_GL`` to
the first headless backend that works here: EGL, then OSMesa (as dm_control does). A user's
``MUJOCO_GL`` is never changed. This module must not import mujoco.
"""

from __future__ import annotations

import ctypes
import dataclasses
import os
import sys
from typing import Callable, Mapping

__all__ = ["HEADLESS_BACKENDS", "BackendChoice", "choose_backend", "has_display", "select_backend"]

HEADLESS_BACKENDS: tuple[str, ...] = ("egl", "osmesa")
"""Headless backends tried in this order when there is no display."""

_EGL_PLATFORM_DEVICE_EXT = 0x313F
_MAX_EGL_DEVICES = 16


@dataclasses.dataclass(frozen=True)
class BackendChoice:
    """What :func:`select_backend` decided for this process.

    :param backend: the ``MUJOCO_GL`` value MuJoCo reads (``""``: its default, GLFW), or None
        when no backend works.
    :param source: ``"user"`` (``MUJOCO_GL`` was set), ``"auto"`` (chosen here), ``"display"``
        (a display exists: MuJoCo's default), ``"platform"`` (not Linux: MuJoCo's default),
        ``"none"`` (headless and no headless backend works) or ``"late"`` (mujoco was imported
        before fbmpc_gym, so its choice stands).
    :param failures: ``(backend, why it does not work)`` for each backend probed and rejected.
    """

    backend: str | None
    source: str
    failures: tuple[tuple[str, str], ...] = ()

    def describe_failures(self) -> str:
        """The rejected backends and why, e.g. ``"egl: no EGL device; osmesa: not found"``."""
        return "; ".join(f"{name}: {why}" for name, why in self.failures)


def has_display(environ: Mapping[str, str]) -> bool:
    """True if ``environ`` names an X11 or Wayland display."""
    return bool(environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))


def probe_egl() -> str | None:
    """None if EGL can initialise a display on some device (what MuJoCo's EGL context needs),
    else why not (its cost with Mesa's software device: ``docs/solver.md``)."""
    try:
        lib = ctypes.CDLL("libEGL.so.1")
    except OSError as exc:
        return f"libEGL.so.1 not loadable ({exc})"
    get_proc = lib.eglGetProcAddress
    get_proc.restype = ctypes.c_void_p
    get_proc.argtypes = [ctypes.c_char_p]
    query_address = get_proc(b"eglQueryDevicesEXT")
    display_address = get_proc(b"eglGetPlatformDisplayEXT")
    if not query_address or not display_address:
        return "EGL lacks the device extensions (EGL_EXT_device_enumeration)"
    query_devices = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
    )(query_address)
    platform_display = ctypes.CFUNCTYPE(
        ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p
    )(display_address)
    initialize = lib.eglInitialize
    initialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    initialize.restype = ctypes.c_uint
    terminate = lib.eglTerminate
    terminate.argtypes = [ctypes.c_void_p]
    terminate.restype = ctypes.c_uint
    devices = (ctypes.c_void_p * _MAX_EGL_DEVICES)()
    count = ctypes.c_int(0)
    if not query_devices(_MAX_EGL_DEVICES, devices, ctypes.byref(count)) or count.value < 1:
        return "no EGL device"
    for i in range(count.value):
        display = platform_display(_EGL_PLATFORM_DEVICE_EXT, devices[i], None)
        if display and initialize(display, None, None):
            # MuJoCo initialises its own display later; leave nothing open here.
            terminate(display)
            return None
    return f"none of {count.value} EGL device(s) initialises"


def probe_osmesa() -> str | None:
    """None if an OSMesa library loads under one of the names PyOpenGL tries, else why not."""
    names = ["libOSMesa.so"] + [f"libOSMesa.so.{i}" for i in range(9, -1, -1)]
    for name in names:
        try:
            lib = ctypes.CDLL(name)
        except OSError:
            continue
        if hasattr(lib, "OSMesaCreateContextExt"):
            return None
    return "libOSMesa not found (Debian/Ubuntu: apt-get install libosmesa6)"


_PROBES: dict[str, Callable[[], str | None]] = {"egl": probe_egl, "osmesa": probe_osmesa}


def choose_backend(
    environ: Mapping[str, str],
    platform: str = sys.platform,
    mujoco_imported: bool = False,
    probes: Mapping[str, Callable[[], str | None]] = _PROBES,
) -> BackendChoice:
    """Decide the backend without changing anything (see :func:`select_backend`).

    :param environ: the process environment.
    :param platform: ``sys.platform``.
    :param mujoco_imported: whether ``mujoco`` is already imported (then its choice stands).
    :param probes: backend name -> probe returning None if it works, else why not.
    """
    user = environ.get("MUJOCO_GL", "").strip()
    if user:
        return BackendChoice(user.lower(), "user")
    if mujoco_imported:
        return BackendChoice("", "late")
    if not platform.startswith("linux"):
        return BackendChoice("", "platform")
    if has_display(environ):
        return BackendChoice("", "display")
    # PyOpenGL binds one platform per process: a preset PYOPENGL_PLATFORM rules out the others.
    pyopengl = environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    failures = []
    for name in HEADLESS_BACKENDS:
        if pyopengl and pyopengl != name:
            failures.append((name, f"PYOPENGL_PLATFORM is {pyopengl!r}"))
            continue
        why = probes[name]()
        if why is None:
            return BackendChoice(name, "auto", tuple(failures))
        failures.append((name, why))
    return BackendChoice(None, "none", tuple(failures))


CHOICE: BackendChoice | None = None
"""The choice made for this process by :func:`select_backend` (None before it runs)."""


def select_backend() -> BackendChoice:
    """Choose the backend for this process once and set ``os.environ["MUJOCO_GL"]`` when
    chosen here (which also hands the choice to worker processes: they skip the probes)."""
    global CHOICE
    if CHOICE is None:
        CHOICE = choose_backend(os.environ, mujoco_imported="mujoco" in sys.modules)
        if CHOICE.source == "auto":
            os.environ["MUJOCO_GL"] = CHOICE.backend
    return CHOICE
