"""The command path: action checks, joint velocity/acceleration limits, gripper binarisation.

An action is 8 numbers: 7 joint velocities (rad/s) and a gripper position (0 open, 1 closed), each
in [-1, 1] like the DROID runtime's clipped actions. Anything else is refused with `ActionError`
and nothing moves.
"""

from __future__ import annotations

import numpy as np
from tokensteer_proto import robot

from .errors import ActionError

ACTION_LOW, ACTION_HIGH = -1.0, 1.0
GRIPPER_THRESHOLD = 0.5


def check_action(action: np.ndarray) -> np.ndarray:
    """Return `action` as a float64 (8,) array, or raise ActionError."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (robot.ACTION_DIM,):
        raise ActionError(f"an action has shape ({robot.ACTION_DIM},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ActionError("action holds NaN or infinity")
    if np.any(a < ACTION_LOW) or np.any(a > ACTION_HIGH):
        raise ActionError(f"action outside [{ACTION_LOW}, {ACTION_HIGH}]: {np.round(a, 4).tolist()}")
    return a


def check_chunk(actions: np.ndarray) -> np.ndarray:
    """Return a validated (H, 8) chunk, or raise ActionError (the whole chunk is refused)."""
    c = np.asarray(actions, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != robot.ACTION_DIM or c.shape[0] < 1:
        raise ActionError(f"a chunk has shape (H, {robot.ACTION_DIM}), got {c.shape}")
    for row in c:
        check_action(row)
    return c


def binarise_gripper(value: float) -> float:
    """DROID's runtime closes the gripper at >= 0.5 and opens it below."""
    return 1.0 if value >= GRIPPER_THRESHOLD else 0.0


class VelocityLimiter:
    """Joint velocity command that respects the Panda's velocity and acceleration limits.

    Called once per physics substep: moves the commanded velocity toward the target by at most
    a_max * dt. A hold (stop) may decelerate faster, so the arm is still within one control
    period whatever its speed, like the Franka controller's stop reaction.
    """

    def __init__(self, substep_dt: float, control_dt: float) -> None:
        self.dt = substep_dt
        self.control_dt = control_dt
        self.v = np.zeros(7)
        self._stop_rate = np.zeros(7)

    def reset(self) -> None:
        self.v = np.zeros(7)

    def begin(self, target: np.ndarray, hold: bool) -> np.ndarray:
        """Start a control period toward `target` (rad/s); returns the clipped target."""
        target = np.clip(target, -robot.JOINT_VELOCITY_LIMIT, robot.JOINT_VELOCITY_LIMIT)
        # A stop's command ramp ends within half a control period, so the joints (which lag the
        # command by a few servo time constants) are still by the end of the period.
        self._stop_rate = np.maximum(robot.JOINT_ACCELERATION_LIMIT, np.abs(self.v) / (self.control_dt / 2 - self.dt)) if hold else robot.JOINT_ACCELERATION_LIMIT
        return target

    def step(self, target: np.ndarray) -> np.ndarray:
        dv = np.clip(target - self.v, -self._stop_rate * self.dt, self._stop_rate * self.dt)
        self.v = self.v + dv
        return self.v
