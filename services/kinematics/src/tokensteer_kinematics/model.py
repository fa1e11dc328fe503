"""The Panda arm in Pinocchio: seven arm joints, a tool frame, the tool-point Jacobian.

Loaded from the same `example-robot-data` URDF the sim uses (`tokensteer_proto.robot`). The
finger joints are locked (the arm model has exactly `ARM_JOINTS`, in action order) and a frame
`tool` is added at `TOOL_OFFSET` in `FLANGE_LINK`, rotated by `GRIPPER_YAW` about the flange z.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pinocchio as pin

from tokensteer_proto import robot

TOOL_FRAME = "tool"


class PandaModel:
    """Forward kinematics and the linear tool-point Jacobian of the 7-joint Panda arm."""

    def __init__(self) -> None:
        full = pin.buildModelFromUrdf(str(robot.panda_description().urdf))
        lock = [full.getJointId(n) for n in full.names[1:] if n not in robot.ARM_JOINTS]
        model = pin.buildReducedModel(full, lock, pin.neutral(full))
        names = tuple(model.names[1:])
        if names != robot.ARM_JOINTS or model.nq != len(robot.ARM_JOINTS):
            raise RuntimeError(f"reduced Panda model has joints {names}, expected {robot.ARM_JOINTS}")
        flange = model.getFrameId(robot.FLANGE_LINK)
        parent = model.frames[flange]
        offset = pin.SE3(pin.utils.rotate("z", robot.GRIPPER_YAW), np.asarray(robot.TOOL_OFFSET, dtype=float))
        self.tool_frame = model.addFrame(
            pin.Frame(TOOL_FRAME, parent.parentJoint, flange, parent.placement * offset, pin.FrameType.OP_FRAME)
        )
        self.model = model
        self.data = model.createData()
        self.lower = np.asarray(robot.JOINT_POSITION_LOWER, dtype=float)
        self.upper = np.asarray(robot.JOINT_POSITION_UPPER, dtype=float)
        self.velocity_limit = np.asarray(robot.JOINT_VELOCITY_LIMIT, dtype=float)

    def _update(self, q: np.ndarray) -> None:
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.tool_frame)

    def tool_position(self, q: np.ndarray) -> np.ndarray:
        """Tool point in the base frame (m)."""
        self._update(np.asarray(q, dtype=float))
        return self.data.oMf[self.tool_frame].translation.copy()

    def tool_pose(self, q: np.ndarray) -> pin.SE3:
        """Tool frame pose in the base frame."""
        self._update(np.asarray(q, dtype=float))
        return pin.SE3(self.data.oMf[self.tool_frame])

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(3, 7) linear Jacobian of the tool point, base-frame axes (LOCAL_WORLD_ALIGNED)."""
        q = np.asarray(q, dtype=float)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        jac = pin.getFrameJacobian(self.model, self.data, self.tool_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return jac[:3].copy()

    def within_limits(self, q: np.ndarray, margin: float = 0.0) -> bool:
        """True if every joint is inside its position limits shrunk by `margin` (rad)."""
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower + margin) and np.all(q <= self.upper - margin))


@lru_cache(maxsize=1)
def default_model() -> PandaModel:
    """One shared model per process (Pinocchio data is not thread-safe: use from one thread)."""
    return PandaModel()
