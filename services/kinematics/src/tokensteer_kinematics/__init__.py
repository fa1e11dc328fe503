"""tokensteer-kinematics: user direction -> Panda joint velocity (Pinocchio J⁺) -> FAST steering tokens.

Library use (offline experiments): `steering_tokens(direction, vector, m, q, gripper, policy_spec)`.
"""

from .model import PandaModel, default_model
from .steering import Limits, SteeringSpec, joint_velocity, resolve_direction, steering_chunk, steering_tokens

__all__ = [
    "Limits",
    "PandaModel",
    "SteeringSpec",
    "default_model",
    "joint_velocity",
    "resolve_direction",
    "steering_chunk",
    "steering_tokens",
]
