"""What the sim shows viewers (`tokensteer view`): the camera images and where things are.

Published at `view_hz`, not every step: a SceneState (every primitive geom's world pose, size and
colour, plus the arm's link origins) and CameraFrames (both cameras, at the policy's resolution or
at `view_size` with a renderer of its own). Viewers need no MuJoCo and never import the sim.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .env import SimEnv
from .render import Cameras
from .scene import NAMES

_KINDS = {
    mujoco.mjtGeom.mjGEOM_BOX: "box",
    mujoco.mjtGeom.mjGEOM_SPHERE: "sphere",
    mujoco.mjtGeom.mjGEOM_CYLINDER: "cylinder",
    mujoco.mjtGeom.mjGEOM_CAPSULE: "capsule",
    mujoco.mjtGeom.mjGEOM_ELLIPSOID: "ellipsoid",
}
_VISIBLE_GROUPS = (0, 1, 2)  # as the cameras render; group 3 holds the arm's collision hulls
BACKDROP_HALF_SIZE = 1.0
"""Geoms larger than this (m, any half-extent) are the room's backdrop walls: left out, they would
only hide the table from a viewer's free camera."""


class SceneGeoms:
    """Which geoms of a compiled model a viewer can draw, and their poses in a given state."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.ids = np.array([g for g in range(model.ngeom)
                             if int(model.geom_type[g]) in _KINDS and int(model.geom_group[g]) in _VISIBLE_GROUPS
                             and model.geom_rgba[g, 3] > 0.0 and model.geom_size[g].max() <= BACKDROP_HALF_SIZE],
                            dtype=np.int64)
        self.names = [model.body(int(model.geom_bodyid[g])).name or "world" for g in self.ids]
        self.kinds = [_KINDS[int(model.geom_type[g])] for g in self.ids]
        self.sizes = model.geom_size[self.ids].astype(np.float64)
        arm_bodies = [int(model.joint(j).bodyid[0]) for j in NAMES.arm_joints]
        self.link_bodies = [int(model.body_parentid[arm_bodies[0]]), *arm_bodies, model.body(NAMES.flange_body).id]
        self.tool_site = model.site(NAMES.tool_site).id

    def fields(self, data: mujoco.MjData) -> dict[str, object]:
        """SceneState fields (without the header) for the state in `data`."""
        quats = np.zeros((len(self.ids), 4))
        for row, g in enumerate(self.ids):
            mujoco.mju_mat2Quat(quats[row], data.geom_xmat[g])
        links = np.vstack([data.xpos[self.link_bodies], data.site_xpos[self.tool_site][None]])
        return {"names": list(self.names), "kinds": list(self.kinds), "sizes": self.sizes,
                "positions": data.geom_xpos[self.ids].copy(), "quats": quats,
                "colors": np.clip(self.model.geom_rgba[self.ids], 0.0, 1.0).astype(np.float64), "links": links}


class ViewSource:
    """Scene and camera data of the current env for viewers; follows env changes (new task or size)."""

    def __init__(self, size: int | None) -> None:
        self.size = size
        """Side of the published images; None: the policy's cameras (no extra rendering context)."""
        self._env: SimEnv | None = None
        self._geoms: SceneGeoms | None = None
        self._cameras: Cameras | None = None

    def _bind(self, env: SimEnv) -> None:
        if env is self._env:
            return
        self.close()
        self._env, self._geoms = env, SceneGeoms(env.model)
        if self.size is not None and env.cameras is not None and (env.cameras.width, env.cameras.height) != (self.size, self.size):
            self._cameras = Cameras(env.model, self.size, self.size)

    def scene(self, env: SimEnv) -> dict[str, object]:
        self._bind(env)
        assert self._geoms is not None
        return self._geoms.fields(env.physics.data)

    def images(self, env: SimEnv) -> tuple[np.ndarray, np.ndarray] | None:
        """(exterior, wrist), or None when the env does not render."""
        self._bind(env)
        cameras = self._cameras or env.cameras
        return None if cameras is None else cameras.both(env.physics.data)

    def close(self) -> None:
        if self._cameras is not None:
            self._cameras.close()
        self._env = self._geoms = self._cameras = None
