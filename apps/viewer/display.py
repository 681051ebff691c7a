"""Is there a display the Open3D GUI can open a window on?

`require_display()` raises `NoDisplayError` (an `R2liveError`, printed by the CLI as one line)
when neither $DISPLAY nor $WAYLAND_DISPLAY is set, or when the X server named by $DISPLAY cannot
be opened. The X check uses libX11 through ctypes (Open3D links it anyway); where libX11 cannot be
loaded the variable alone decides.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

from r2live_ti.errors import R2liveError

log = logging.getLogger(__name__)

NO_DISPLAY_MESSAGE = "no display: set DISPLAY or run under xvfb-run (e.g. `xvfb-run -a r2live-mapper view DIR`)"


class NoDisplayError(R2liveError):
    """No display is available for the desktop viewer."""


def _x_display_opens(name: str) -> bool | None:
    """True/False when libX11 answers whether `name` opens; None when libX11 is not loadable."""
    lib = ctypes.util.find_library("X11")
    if not lib:
        return None
    try:
        x11 = ctypes.CDLL(lib)
    except OSError:
        return None
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    handle = x11.XOpenDisplay(name.encode())
    if not handle:
        return False
    x11.XCloseDisplay(handle)
    return True


def display_available(env: dict | None = None) -> bool:
    """Whether a window can be opened (see the module docstring)."""
    env = os.environ if env is None else env
    if env.get("WAYLAND_DISPLAY") and not env.get("DISPLAY"):
        return True  # GLFW talks to Wayland itself; nothing cheap to probe
    name = env.get("DISPLAY", "")
    if not name:
        return False
    ok = _x_display_opens(name)
    return True if ok is None else ok


def require_display(env: dict | None = None) -> None:
    """Raise NoDisplayError with a one-line fix unless a display is available."""
    env = os.environ if env is None else env
    if display_available(env):
        return
    name = env.get("DISPLAY", "")
    if name:
        raise NoDisplayError(f"no display: cannot open the X display {name!r}; set DISPLAY to a running "
                             "X server or run under xvfb-run")
    raise NoDisplayError(NO_DISPLAY_MESSAGE)
