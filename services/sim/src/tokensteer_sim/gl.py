"""MuJoCo's offscreen GL backend: chosen before MuJoCo is imported, checked before anything renders.

MuJoCo reads `MUJOCO_GL` once, when `mujoco` is first imported (PyOpenGL reads `PYOPENGL_PLATFORM`
the same way), and a wrong choice shows up much later: `FatalError: an OpenGL platform library has
not been loaded` at the first `Renderer`, or a renderer that never returns. So:

- `select_backend()` runs when `tokensteer_sim` is imported, first thing. An explicit `MUJOCO_GL`
  always wins; otherwise EGL when libEGL is installed, else OSMesa. Entry points that may render
  import `tokensteer_sim` before anything else can import `mujoco`.
- `require_offscreen()` runs before every renderer is made: if MuJoCo was imported with a backend
  that cannot render here (e.g. GLFW without a display, because something imported `mujoco` before
  `tokensteer_sim`), it raises `RenderError` saying what to do.
- `probe()` renders one tiny frame (with a deadline), so the sim refuses to start when it cannot render.
"""

from __future__ import annotations

import ctypes.util
import os
import sys
import threading
import time

from .errors import RenderError

OFFSCREEN = ("egl", "osmesa")
"""Backends that render without a display."""

_CONTEXT_MODULES = {"mujoco.egl": "egl", "mujoco.osmesa": "osmesa", "mujoco.glfw": "glfw", "mujoco.cgl": "cgl"}


def select_backend() -> str | None:
    """Set `MUJOCO_GL` (and PyOpenGL's platform) if unset; return the backend chosen, or None.

    Setting it after `mujoco` was imported cannot change this process's MuJoCo (see
    `require_offscreen`), but child processes still inherit the choice.
    """
    chosen = os.environ.get("MUJOCO_GL")
    if not chosen:
        if ctypes.util.find_library("EGL"):
            chosen = "egl"
        elif ctypes.util.find_library("OSMesa"):
            chosen = "osmesa"
        else:
            return None
        os.environ["MUJOCO_GL"] = chosen
    if chosen in OFFSCREEN:  # PyOpenGL's platform of the same name (it has none called glfw)
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    return chosen


def loaded_backend() -> str | None:
    """The GL backend of the MuJoCo imported in this process ('egl', 'osmesa', 'glfw', ...),
    'unavailable' when its backend failed to load, None when `mujoco` is not imported yet."""
    mujoco = sys.modules.get("mujoco")
    if mujoco is None:
        return None
    context = getattr(mujoco, "GLContext", None)
    return _CONTEXT_MODULES.get(getattr(context, "__module__", ""), "unavailable")


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def require_offscreen() -> str:
    """Import MuJoCo (if not yet) and return the backend it renders with; raise RenderError if it cannot render here."""
    import mujoco  # noqa: F401  (imported after select_backend() ran at package import)

    loaded = loaded_backend()
    if loaded in OFFSCREEN or (loaded in ("glfw", "cgl") and _has_display()):
        return loaded
    wanted = os.environ.get("MUJOCO_GL")
    if loaded == "unavailable":  # MuJoCo caught the backend's ImportError and kept it for later
        failure = getattr(sys.modules.get("mujoco.rendering.classic.gl_context"), "_import_error", "unknown error")
        raise RenderError(f"MuJoCo cannot render: its GL backend (MUJOCO_GL={wanted!r}, "
                          f"PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM')!r}) failed to load: {failure}"[:500])
    if wanted in OFFSCREEN and loaded != wanted:
        fix = (f"mujoco was imported before MUJOCO_GL={wanted} was set: export MUJOCO_GL={wanted} before the process "
               "starts, or import tokensteer_sim before anything imports mujoco")
    else:
        fix = "export MUJOCO_GL=egl (or osmesa) before the process starts"
    raise RenderError(f"MuJoCo cannot render: it loaded the {loaded!r} GL backend and there is no display "
                      f"(MUJOCO_GL={wanted!r}, PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM')!r}); {fix}")


def make_renderer(model, height: int, width: int):
    """A `mujoco.Renderer` for `model` on this thread, or RenderError (never MuJoCo's FatalError)."""
    backend = require_offscreen()
    import mujoco

    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # mujoco.FatalError and friends: no GL context could be made
        raise RenderError(f"MuJoCo's {backend} backend cannot make a GL context: {type(exc).__name__}: {exc}"[:500]) from exc


def probe(timeout_s: float = 60.0) -> dict[str, object]:
    """Render one 8x8 frame of an empty scene; return {"gl": backend, "probe_s": seconds} or raise RenderError.

    The frame is rendered on a thread of its own (its GL context dies with it), so that a backend
    that hangs makes this raise after `timeout_s` instead of hanging the caller.
    """
    outcome: list[object] = []

    def render() -> None:
        try:
            import mujoco

            model = mujoco.MjModel.from_xml_string('<mujoco><visual><global offwidth="8" offheight="8"/></visual></mujoco>')
            renderer = make_renderer(model, 8, 8)
            try:
                renderer.update_scene(mujoco.MjData(model))
                frame = renderer.render()
            finally:
                renderer.close()
            outcome.append(RenderError(f"rendered a {frame.shape} frame, not 8x8x3") if frame.shape != (8, 8, 3) else loaded_backend())
        except Exception as exc:  # handed to the caller
            outcome.append(exc)

    started = time.monotonic()
    worker = threading.Thread(target=render, name="render-probe", daemon=True)
    worker.start()
    worker.join(timeout_s)
    if not outcome:
        raise RenderError(f"rendering a test frame did not finish within {timeout_s:.0f} s (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r})")
    if isinstance(outcome[0], RenderError):
        raise outcome[0]
    if isinstance(outcome[0], Exception):
        raise RenderError(f"rendering a test frame failed: {type(outcome[0]).__name__}: {outcome[0]}"[:500]) from outcome[0]
    return {"gl": outcome[0], "probe_s": round(time.monotonic() - started, 3)}
