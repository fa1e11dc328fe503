"""The simulated robot: compiled model + data, one 15 Hz control step = 33 physics substeps."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from tokensteer_proto import robot

from .control import VelocityLimiter, binarise_gripper, check_action
from .scene import CONTROL_SUBSTEPS, FINGER_HALF_STROKE, NAMES


@dataclass(frozen=True)
class ArmState:
    q: np.ndarray
    qd: np.ndarray
    gripper: float
    """Gripper closure, 0 open (85 mm) .. 1 closed."""
    ee_pos: np.ndarray
    ee_quat: np.ndarray
    """Tool orientation (w, x, y, z)."""


class Physics:
    """A MuJoCo model/data pair with the robot's command path."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.arm_qpos = np.array([model.joint(j).qposadr[0] for j in NAMES.arm_joints])
        self.arm_dof = np.array([model.joint(j).dofadr[0] for j in NAMES.arm_joints])
        self.arm_act = np.array([model.actuator(a).id for a in NAMES.arm_actuators])
        self.arm_vel_act = np.array([model.actuator(a).id for a in NAMES.arm_velocity_actuators])
        self.arm_actadr = np.array([model.actuator_actadr[i] for i in self.arm_act])
        self.grip_act = model.actuator(NAMES.gripper_actuator).id
        self.finger_qpos = np.array([model.joint(j).qposadr[0] for j in NAMES.finger_joints])
        self.tool_site = model.site(NAMES.tool_site).id
        self.finger_geoms = frozenset(model.geom(g).id for g in NAMES.finger_geoms)
        self.control_dt = 1.0 / robot.CONTROL_HZ
        self.limiter = VelocityLimiter(model.opt.timestep, self.control_dt)
        self.gripper_cmd = 0.0
        self.last_velocity_cmd = np.zeros(7)

    # -- episode --------------------------------------------------------------------------
    def reset(self, q: np.ndarray = robot.HOME_Q) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.set_arm(q)
        self.limiter.reset()
        self.gripper_cmd = 0.0
        self.last_velocity_cmd = np.zeros(7)
        self.data.ctrl[self.grip_act] = FINGER_HALF_STROKE
        self.data.qpos[self.finger_qpos] = FINGER_HALF_STROKE
        mujoco.mj_forward(self.model, self.data)

    def set_arm(self, q: np.ndarray) -> None:
        self.data.qpos[self.arm_qpos] = q
        self.data.qvel[self.arm_dof] = 0.0
        self.data.act[self.arm_actadr] = q

    def settle(self, steps: int = 10) -> None:
        """Let objects come to rest with the arm holding still (before an episode starts)."""
        for _ in range(steps):
            self.step(np.zeros(8), hold=True)

    # -- control ----------------------------------------------------------------------------
    def step(self, action: np.ndarray, hold: bool = False) -> None:
        """Execute one checked action for one control period (raises ActionError, nothing moves).

        `hold=True` ignores the action's arm part: zero joint velocity, gripper kept as it is.
        """
        if hold:
            target = np.zeros(7)
        else:
            a = check_action(action)
            target = a[:7]
            self.gripper_cmd = binarise_gripper(float(a[7]))
        target = self.limiter.begin(target, hold)
        self.last_velocity_cmd = target
        self.data.ctrl[self.grip_act] = FINGER_HALF_STROKE * (1.0 - self.gripper_cmd)
        for _ in range(CONTROL_SUBSTEPS):
            v = self.limiter.step(target)
            self.data.ctrl[self.arm_act] = v
            self.data.ctrl[self.arm_vel_act] = v
            mujoco.mj_step(self.model, self.data)

    # -- state ------------------------------------------------------------------------------
    def arm_state(self) -> ArmState:
        d = self.data
        opening = float(np.sum(d.qpos[self.finger_qpos]))
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[self.tool_site])
        return ArmState(
            q=d.qpos[self.arm_qpos].copy(),
            qd=d.qvel[self.arm_dof].copy(),
            gripper=float(np.clip(1.0 - opening / robot.GRIPPER_STROKE, 0.0, 1.0)),
            ee_pos=d.site_xpos[self.tool_site].copy(),
            ee_quat=quat,
        )

    @property
    def tool_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.tool_site].copy()

    @property
    def tool_mat(self) -> np.ndarray:
        return self.data.site_xmat[self.tool_site].reshape(3, 3).copy()

    def tool_jacobian(self) -> np.ndarray:
        """6x7 world-frame Jacobian (linear; angular) of the tool point w.r.t. the arm joints."""
        jp = np.zeros((3, self.model.nv))
        jr = np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, self.data, jp, jr, self.tool_site)
        return np.vstack([jp[:, self.arm_dof], jr[:, self.arm_dof]])

    def touching(self, geom_ids: frozenset[int] | set[int], others: frozenset[int] | set[int]) -> bool:
        """True if any contact pairs a geom of `geom_ids` with one of `others`."""
        d = self.data
        for i in range(d.ncon):
            g1, g2 = int(d.contact.geom1[i]), int(d.contact.geom2[i])
            if (g1 in geom_ids and g2 in others) or (g2 in geom_ids and g1 in others):
                return True
        return False

    def grasped(self, body_geoms: frozenset[int] | set[int]) -> bool:
        """Both finger pads touch the body and the gripper is commanded closed."""
        if self.gripper_cmd < 0.5:
            return False
        left, right = (self.model.geom(g).id for g in NAMES.finger_geoms)
        return self.touching({left}, body_geoms) and self.touching({right}, body_geoms)
