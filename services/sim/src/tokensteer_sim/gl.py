"""Pick MuJoCo's offscreen GL backend before MuJoCo is imported: EGL, else OSMesa.

MuJoCo reads `MUJOCO_GL` once, at import. An explicit `MUJOCO_GL` always wins; otherwise we pick
EGL when libEGL is installed and fall back to OSMesa when only libOSMesa is.
"""

from __future__ import annotations

import ctypes.util
import os


def select_backend() -> str | None:
    """Set `MUJOCO_GL` (and PyOpenGL's platform) if unset; return the backend in use or None."""
    chosen = os.environ.get("MUJOCO_GL")
    if not chosen:
        if ctypes.util.find_library("EGL"):
            chosen = "egl"
        elif ctypes.util.find_library("OSMesa"):
            chosen = "osmesa"
        else:
            return None
        os.environ["MUJOCO_GL"] = chosen
    os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    return chosen
