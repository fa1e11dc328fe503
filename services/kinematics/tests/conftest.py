"""Fixtures: the Panda URDF loaded into MuJoCo (real physics), a synthetic policy spec."""

from __future__ import annotations

import re

import mujoco
import numpy as np
import pytest

from tokensteer_proto import robot
from synthetic_kinematics import synthetic_policy_spec

CONTROL_DT = 1.0 / robot.CONTROL_HZ
SUBSTEPS = 33


def panda_mujoco_model() -> mujoco.MjModel:
    """The example-robot-data Panda URDF in MuJoCo: collision STLs with absolute paths, visuals
    dropped (MuJoCo cannot read DAE), fingers fixed, no gravity, no contacts, a `tool` site at
    TOOL_OFFSET on the flange and one `intvelocity` servo per arm joint."""
    desc = robot.panda_description()
    urdf = desc.urdf.read_text()
    urdf = re.sub(r"<visual>.*?</visual>", "", urdf, flags=re.S)
    urdf = urdf.replace("package://example-robot-data/robots/panda_description/", f"{desc.root}/")
    urdf = re.sub(r'(<joint name="panda_finger_joint\d" type=)"prismatic"', r'\1"fixed"', urdf)
    urdf = re.sub(r"(<robot [^>]*>)", r'\1<mujoco><compiler fusestatic="false" discardvisual="false"/></mujoco>', urdf, count=1)
    spec = mujoco.MjSpec.from_string(urdf)
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    spec.option.timestep = CONTROL_DT / SUBSTEPS
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    flange = spec.body(robot.FLANGE_LINK)
    flange.add_site(name="tool", pos=list(robot.TOOL_OFFSET))
    for name in robot.ARM_JOINTS:
        spec.joint(name).armature = 0.1
        act = spec.add_actuator(name=f"{name}_v", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_intvelocity(kp=4000.0, dampratio=1.0, inheritrange=True)
    model = spec.compile()
    assert model.nu == 7 and model.nq == 7
    return model


class ArmSim:
    """Runs commanded joint velocities on the MuJoCo Panda at the control rate."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.site = model.site("tool").id
        self.qadr = [model.joint(n).qposadr[0] for n in robot.ARM_JOINTS]

    def reset(self, q: np.ndarray) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.qadr] = q
        self.data.act[:] = q  # intvelocity: the servo target starts where the arm is
        mujoco.mj_forward(self.model, self.data)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self.qadr].copy()

    def tool(self) -> np.ndarray:
        return self.data.site_xpos[self.site].copy()

    def step(self, qdot: np.ndarray) -> None:
        """Command `qdot` (rad/s) for one control period."""
        self.data.ctrl[:] = qdot
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)

    def tool_at(self, q: np.ndarray) -> np.ndarray:
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy()


@pytest.fixture(scope="session")
def mj_model() -> mujoco.MjModel:
    return panda_mujoco_model()


@pytest.fixture
def arm(mj_model) -> ArmSim:
    return ArmSim(mj_model)


@pytest.fixture(scope="session")
def policy_spec():
    return synthetic_policy_spec(seed=0, n=600)
