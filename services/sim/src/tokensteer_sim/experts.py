"""Scripted experts: a Cartesian waypoint script driven through the MuJoCo tool Jacobian.

Each waypoint is a tool position, a yaw about the world z axis (tool pointing down), a gripper
command and a tolerance; the controller turns the pose error into a Cartesian twist, the twist
into joint velocities with a damped pseudo-inverse (plus a null-space pull toward home), and
scales the result into the [-1, 1] action box. Outputs are ordinary 8-D actions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from tokensteer_proto import robot

from .physics import Physics
from .tasks.base import Expert

HOME_ROT = np.diag([1.0, -1.0, -1.0])
"""Tool orientation at HOME_Q: tool z down, tool x along world x."""


def tool_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ HOME_ROT


def grasp_yaw(object_yaw: float, symmetry: float) -> float:
    """Tool yaw that closes the fingers across the object's y axis; `symmetry` = pi/2 (cube) or pi."""
    # Fingers open along tool y = Rz(yaw) (0, -1, 0); across object y means yaw = object_yaw (mod symmetry).
    return (object_yaw + symmetry / 2) % symmetry - symmetry / 2


def rotation_error(r: np.ndarray, r_goal: np.ndarray) -> np.ndarray:
    return 0.5 * sum(np.cross(r[:, i], r_goal[:, i]) for i in range(3))


@dataclass
class Waypoint:
    pos: np.ndarray | Callable[[Physics], np.ndarray]
    yaw: float | Callable[[Physics], float] = 0.0
    gripper: float = 0.0
    tol: float = 0.01
    wait: int = 0
    """Control steps to stay after arriving (e.g. for the gripper to close)."""
    max_steps: int = 120
    speed: float = 0.35
    require: Callable[[Physics], bool] | None = None
    """Checked when the waypoint ends; if false, go back `retry_back` waypoints (e.g. a missed grasp)."""
    retry_back: int = 0


@dataclass
class CartesianController:
    """Pose error -> joint velocities through the tool Jacobian."""

    kp: float = 6.0
    kr: float = 3.0
    max_speed: float = 0.35
    max_rot_speed: float = 1.5
    damping: float = 0.02
    null_gain: float = 0.5
    action_limit: float = 0.95

    def joint_velocity(self, physics: Physics, pos: np.ndarray, rot: np.ndarray, speed: float | None = None) -> np.ndarray:
        err = pos - physics.tool_pos
        v = self.kp * err
        vmax = speed or self.max_speed
        n = np.linalg.norm(v)
        if n > vmax:
            v *= vmax / n
        w = self.kr * rotation_error(physics.tool_mat, rot)
        n = np.linalg.norm(w)
        if n > self.max_rot_speed:
            w *= self.max_rot_speed / n
        jac = physics.tool_jacobian()
        jjt = jac @ jac.T + self.damping**2 * np.eye(6)
        pinv = jac.T @ np.linalg.solve(jjt, np.eye(6))
        q = physics.arm_state().q
        qd = pinv @ np.concatenate([v, w])
        qd += (np.eye(7) - pinv @ jac) @ (self.null_gain * (robot.HOME_Q - q))
        peak = np.max(np.abs(qd))
        if peak > self.action_limit:
            qd *= self.action_limit / peak
        return qd


@dataclass
class WaypointExpert(Expert):
    """Follows a list of waypoints; waypoint targets may be callables evaluated at its start."""

    waypoints: list[Waypoint]
    controller: CartesianController = field(default_factory=CartesianController)
    index: int = 0
    max_retries: int = 3
    retries: int = 0
    _steps: int = 0
    _arrived: int = -1
    _goal: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints)

    def act(self, physics: Physics) -> np.ndarray:
        if self.done:
            return np.array([0.0] * 7 + [self.waypoints[-1].gripper if self.waypoints else 0.0])
        wp = self.waypoints[self.index]
        if self._goal is None:
            pos = wp.pos(physics) if callable(wp.pos) else np.asarray(wp.pos, dtype=float)
            yaw = wp.yaw(physics) if callable(wp.yaw) else wp.yaw
            self._goal = (np.asarray(pos, dtype=float), tool_rotation(yaw))
        pos, rot = self._goal
        qd = self.controller.joint_velocity(physics, pos, rot, wp.speed)
        self._steps += 1
        close = np.linalg.norm(pos - physics.tool_pos) < wp.tol and np.linalg.norm(rotation_error(physics.tool_mat, rot)) < 0.05
        if close and self._arrived < 0:
            self._arrived = self._steps
        if (self._arrived >= 0 and self._steps - self._arrived >= wp.wait) or self._steps >= wp.max_steps:
            if wp.require is not None and not wp.require(physics) and self.retries < self.max_retries:
                self.retries += 1
                self.index -= wp.retry_back
            else:
                self.index += 1
            self._steps, self._arrived, self._goal = 0, -1, None
        return np.concatenate([qd, [wp.gripper]])


def pick_and_place(
    obj_pos: Callable[[Physics], np.ndarray],
    obj_yaw: Callable[[Physics], float],
    place_pos: Callable[[Physics], np.ndarray],
    grasp_z: float,
    place_z: float,
    place_yaw: Callable[[Physics], float] | None = None,
    carry_z: float = 0.2,
    lift_after: bool = True,
    held: Callable[[Physics], bool] | None = None,
) -> list[Waypoint]:
    """Waypoints of one pick-and-place: above, down, close, lift, carry, down, open, up.

    The approach is level first: the tool travels to above the object at its current height (or
    at `carry_z` if it is lower), then descends. That is how DROID's teleoperators move and what a
    steering chunk looks like (a level velocity), so a policy trained on these demonstrations can
    complete steering tokens toward any object instead of starting with a common descent.
    With `held`, a lift that ends without the object in the fingers goes back and tries again.
    """

    def above(fn, z):
        return lambda p: np.array([*fn(p)[:2], z])

    pick_xy: dict[str, np.ndarray] = {}

    def remember(p: Physics) -> np.ndarray:
        pick_xy["xy"] = obj_pos(p)[:2].copy()
        pick_xy["yaw"] = obj_yaw(p)
        return np.array([*pick_xy["xy"], max(carry_z, float(p.tool_pos[2]))])

    yaw_at_pick = lambda p: pick_xy.get("yaw", obj_yaw(p))
    drop_yaw = place_yaw or yaw_at_pick
    wps = [
        Waypoint(remember, yaw=lambda p: obj_yaw(p), gripper=0.0, tol=0.015, max_steps=120),
        Waypoint(lambda p: np.array([*obj_pos(p)[:2], grasp_z + 0.06]), yaw=yaw_at_pick, gripper=0.0, tol=0.01, max_steps=60),
        Waypoint(lambda p: np.array([*obj_pos(p)[:2], grasp_z]), yaw=yaw_at_pick, gripper=0.0, tol=0.008, wait=1, max_steps=60, speed=0.2),
        Waypoint(lambda p: np.array([*p.tool_pos[:2], grasp_z]), yaw=yaw_at_pick, gripper=1.0, tol=0.015, wait=6, max_steps=20),
        Waypoint(lambda p: np.array([*p.tool_pos[:2], grasp_z + 0.06]), yaw=yaw_at_pick, gripper=1.0, tol=0.02, max_steps=40,
                 require=held, retry_back=4),
        Waypoint(lambda p: np.array([*p.tool_pos[:2], carry_z]), yaw=yaw_at_pick, gripper=1.0, tol=0.02, max_steps=60),
        Waypoint(above(place_pos, carry_z), yaw=drop_yaw, gripper=1.0, tol=0.015, max_steps=120),
        Waypoint(above(place_pos, place_z), yaw=drop_yaw, gripper=1.0, tol=0.008, max_steps=60, speed=0.2),
        Waypoint(lambda p: p.tool_pos.copy(), yaw=drop_yaw, gripper=0.0, tol=0.02, wait=5, max_steps=15),
    ]
    if lift_after:
        wps.append(Waypoint(lambda p: np.array([*p.tool_pos[:2], carry_z]), yaw=drop_yaw, gripper=0.0, tol=0.02, max_steps=40))
    return wps
