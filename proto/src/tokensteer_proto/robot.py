"""The robot description shared by the sim and kinematics services (one source of truth).

DROID's arm is a Franka Panda with a Robotiq 2F-85 gripper. We load the Panda from
`example-robot-data` (its URDF ships in the wheel, nothing is downloaded) and define the tool
point — the centre between the fingertips of our 2F-85 stand-in — as a fixed offset from the
flange `panda_link8`. The sim builds its gripper so its fingertips sit exactly there, and the
kinematics service computes its Jacobian there.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
"""The seven arm joints, in action order (actions 0–6 are their velocities, rad/s)."""

FLANGE_LINK = "panda_link8"
"""The link the gripper is mounted on."""

TOOL_OFFSET = np.array([0.0, 0.0, 0.16])
"""Tool point in the flange frame (m): 2F-85 base height plus finger length, fingertip centre."""

GRIPPER_YAW = -np.pi / 4
"""Rotation of the gripper about the flange z axis, as the Panda hand is mounted (rad)."""

GRIPPER_STROKE = 0.085
"""Robotiq 2F-85 maximum opening between the fingers (m)."""

# Franka Panda datasheet limits (rad/s, rad/s^2), joints 1..7.
JOINT_VELOCITY_LIMIT = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
JOINT_ACCELERATION_LIMIT = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
JOINT_POSITION_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_POSITION_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])

HOME_Q = np.array([0.0, -0.35, 0.0, -2.2, 0.0, 1.85, np.pi / 4])
"""A comfortable start pose: tool point over the table in front of the base, pointing down."""

CONTROL_HZ = 15.0
"""DROID's control rate."""

ACTION_DIM = 8
"""7 joint velocities + 1 gripper position (0 open, 1 closed)."""


def state_vector(joint_position, gripper: float) -> np.ndarray:
    """The policy's proprioception: 7 joint positions + gripper closure (0 open, 1 closed), float64.
    Recorded demonstrations, the training data and the policy's prompt all use this one layout."""
    return np.concatenate([np.asarray(joint_position, dtype=np.float64).reshape(7), [float(gripper)]])


def check_policy_spec(spec) -> None:
    """Refuse (SpecMismatchError) a policy spec (`messages.PolicySpec`) this robot cannot execute:
    another action space, action size or control rate. Kinematics and the sim both ask this."""
    from .errors import SpecMismatchError

    if spec.action_space != "joint_velocity" or spec.action_dim != ACTION_DIM or abs(spec.control_hz - CONTROL_HZ) > 1e-6:
        raise SpecMismatchError(
            f"policy {spec.spec_version} speaks {spec.action_dim}-D {spec.action_space} at {spec.control_hz} Hz; "
            f"this robot executes {ACTION_DIM}-D joint_velocity (7 joint velocities + gripper) at {CONTROL_HZ} Hz")


@dataclass(frozen=True)
class PandaDescription:
    """Paths of the Panda description files inside the installed `example-robot-data`."""

    root: Path
    """`.../robots/panda_description`; the URDF's `package://` paths resolve against its parent."""

    @property
    def urdf(self) -> Path:
        return self.root / "urdf" / "panda.urdf"

    @property
    def package_dir(self) -> Path:
        """Directory that `package://example-robot-data/robots/...`-style paths are relative to."""
        return self.root.parent.parent.parent

    def mesh(self, link: str, kind: str = "collision") -> Path:
        suffix = "stl" if kind == "collision" else "dae"
        return self.root / "meshes" / kind / f"{link}.{suffix}"


def panda_description() -> PandaDescription:
    """Locate the Panda description shipped by the `example-robot-data` wheel.

    Raises FileNotFoundError with the paths it tried when the package is not installed.
    """
    import sysconfig

    root = Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix/share/example-robot-data/robots/panda_description"
    if (root / "urdf" / "panda.urdf").is_file():
        return PandaDescription(root)
    raise FileNotFoundError(f"Panda URDF not found; install example-robot-data. Looked in {root}")
