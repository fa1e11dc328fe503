"""drawer: put the toy banana into the open drawer, then slide the drawer fully closed."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from ..experts import Waypoint, WaypointExpert, grasp_yaw, pick_and_place
from ..objects import DRAWER_INNER, DRAWER_TRAVEL, banana, cabinet_with_drawer
from ..physics import Physics
from .base import Expert, Task, register
from .blocks import body_pos, body_yaw

CLOSED_TOL = 0.008
"""The drawer counts as fully closed within 8 mm of its stop."""
NEAR = 0.03
"""The simulated user lets the policy act once the tool is this close (horizontally) to its goal (m)."""
PUSH_Z = 0.045


@register
class Drawer(Task):
    name = "drawer"
    instructions = ("put the banana in the drawer and close the drawer",)
    max_steps = 900

    def build(self, spec: mujoco.MjSpec) -> None:
        self.cabinet, self.drawer, self.slide = cabinet_with_drawer(spec)
        banana(spec)

    def bind(self, physics: Physics) -> None:
        super().bind(physics)
        m = physics.model
        self.slide_qpos = m.joint(self.slide).qposadr[0]
        self.slide_dof = m.joint(self.slide).dofadr[0]
        bid = m.body("banana").id
        self.banana_geoms = frozenset(i for i in range(m.ngeom) if m.geom_bodyid[i] == bid)

    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        front_x = 0.52 + rng.uniform(-0.02, 0.02)
        cab_y = rng.uniform(-0.04, 0.04)
        self.set_mocap(physics, self.cabinet, [front_x, cab_y, 0.0])
        physics.data.qpos[self.slide_qpos] = DRAWER_TRAVEL * rng.uniform(0.85, 0.95)
        side = 1.0 if rng.random() < 0.5 else -1.0
        xy = [0.40 + rng.uniform(-0.03, 0.03), side * (0.24 + rng.uniform(-0.02, 0.02))]
        self.set_free_pose(physics, "banana", [*xy, 0.017], rng.uniform(-0.5, 0.5))

    def opening(self, physics: Physics) -> float:
        return float(physics.data.qpos[self.slide_qpos])

    def banana_in_drawer(self, physics: Physics) -> bool:
        d = physics.data.body(self.drawer)
        local = d.xmat.reshape(3, 3).T @ (body_pos(physics, "banana") - d.xpos)
        depth, width, height = DRAWER_INNER
        return bool(
            0.0 < local[0] < depth and abs(local[1]) < width / 2 and local[2] < height
            and not physics.touching(physics.finger_geoms, self.banana_geoms)
        )

    def success(self, physics: Physics) -> bool:
        return self.banana_in_drawer(physics) and self.opening(physics) < CLOSED_TOL

    def progress(self, physics: Physics) -> float:
        if not self.banana_in_drawer(physics):
            return 0.0
        return 1.0 if self.opening(physics) < CLOSED_TOL else 0.5

    def info(self) -> dict[str, Any]:
        return {"drawer_opening": self.opening(self.physics)}

    def layout(self) -> dict[str, float]:
        cab, banana_xy = self.physics.data.body(self.cabinet).xpos, body_pos(self.physics, "banana")
        return {"cabinet_x": round(float(cab[0]), 5), "cabinet_y": round(float(cab[1]), 5),
                "banana_x": round(float(banana_xy[0]), 5), "banana_y": round(float(banana_xy[1]), 5)}

    def drop_point(self, p: Physics) -> np.ndarray:
        """Centre of the part of the open drawer that sticks out of the cabinet."""
        d = p.data.body(self.drawer)
        return d.xpos + d.xmat.reshape(3, 3) @ np.array([max(self.opening(p) / 2, 0.04), 0.0, 0.0])

    def user_goal(self, physics: Physics) -> tuple[np.ndarray | None, str]:
        """What the paper's users did: bring the tool over the banana and let the policy grasp it,
        carry it over the open drawer and let the policy drop it, then go behind the drawer front,
        down, and push it shut."""
        tool = physics.tool_pos
        level = float(np.clip(tool[2], 0.10, 0.25))
        in_drawer = self.banana_in_drawer(physics)
        if in_drawer and self.opening(physics) < CLOSED_TOL:
            return None, "done"
        if not in_drawer:
            held = physics.grasped(self.banana_geoms)
            goal = self.drop_point(physics) if held else body_pos(physics, "banana")
            if np.linalg.norm(goal[:2] - tool[:2]) < NEAR:
                return None, "over the drawer: the policy drops" if held else "over the banana: the policy grasps"
            return np.array([goal[0], goal[1], level]), "carry the banana to the drawer" if held else "go to the banana"
        front = physics.data.geom(f"{self.cabinet}_front").xpos
        cab = physics.data.body(self.cabinet).xpos
        behind = np.array([front[0] - 0.05, cab[1], PUSH_Z])
        if tool[2] < 0.07 and abs(tool[1] - cab[1]) < NEAR and tool[0] < front[0]:  # low, at the front: push
            return np.array([cab[0] - 0.02, cab[1], PUSH_Z]), "push the drawer shut"
        if np.linalg.norm(behind[:2] - tool[:2]) > NEAR:
            return np.array([behind[0], behind[1], max(tool[2], 0.18)]), "go behind the drawer front"
        return behind, "go down behind the drawer front"

    def expert(self, physics: Physics, rng: np.random.Generator) -> Expert:
        def front(p: Physics) -> np.ndarray:
            return p.data.geom(f"{self.cabinet}_front").xpos.copy()

        wps = pick_and_place(
            obj_pos=lambda p: body_pos(p, "banana"),
            obj_yaw=lambda p: grasp_yaw(body_yaw(p, "banana") + np.pi / 2, np.pi),
            place_pos=self.drop_point,
            grasp_z=0.018,
            place_z=0.15,
            place_yaw=lambda p: np.pi / 2,
            held=lambda p: p.grasped(self.banana_geoms),
        )
        cab_y = lambda p: p.data.body(self.cabinet).xpos[1]
        push_z = 0.045
        wps += [
            Waypoint(lambda p: np.array([front(p)[0] - 0.07, cab_y(p), 0.18]), gripper=1.0, tol=0.015, max_steps=80),
            Waypoint(lambda p: np.array([front(p)[0] - 0.05, cab_y(p), push_z]), gripper=1.0, tol=0.01, max_steps=60),
            Waypoint(lambda p: np.array([p.data.body(self.cabinet).xpos[0] - 0.02, cab_y(p), push_z]),
                     gripper=1.0, tol=0.006, max_steps=120, speed=0.12),
            Waypoint(lambda p: np.array([p.tool_pos[0] - 0.05, cab_y(p), 0.15]), gripper=1.0, tol=0.02, max_steps=40),
        ]
        return WaypointExpert(wps)
