"""Offscreen rendering of the two cameras (EGL, else OSMesa; see `gl.py`). Shadows off by default."""

from __future__ import annotations

import mujoco
import numpy as np

from .gl import make_renderer
from .scene import NAMES


class Cameras:
    """Renders the exterior and wrist cameras at one resolution. Use as a context manager or close()."""

    def __init__(self, model: mujoco.MjModel, width: int = 224, height: int = 224, shadows: bool = False) -> None:
        if not (8 <= width <= 512 and 8 <= height <= 512):
            raise ValueError(f"camera resolution {width}x{height} must be within 8..512 per side")
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self.width, self.height = width, height
        self._renderer = make_renderer(model, height, width)  # RenderError, never a FatalError deep in MuJoCo
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 0
        self._opt.geomgroup[0] = self._opt.geomgroup[1] = self._opt.geomgroup[2] = 1  # group 3 = robot collision hulls

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        self._renderer.update_scene(data, camera=camera, scene_option=self._opt)
        return self._renderer.render().copy()

    def both(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(exterior, wrist) RGB uint8 images."""
        return self.render(data, NAMES.exterior_camera), self.render(data, NAMES.wrist_camera)

    def close(self) -> None:
        """Free the GL context. A context is bound to the thread that made it; from another thread
        (e.g. a service closed from the main thread) we leave it to process exit instead."""
        try:
            self._renderer.close()
        except Exception:
            for attr in ("_gl_context", "_mjr_context"):  # keep the renderer's __del__ from retrying
                if hasattr(self._renderer, attr):
                    setattr(self._renderer, attr, None)

    def __enter__(self) -> "Cameras":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
