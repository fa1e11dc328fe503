"""Pinocchio kinematics and steering checked against MuJoCo physics of the same URDF."""

from __future__ import annotations

import numpy as np
import pytest

from tokensteer_proto import messages, robot
from tokensteer_kinematics.model import default_model
from tokensteer_kinematics.steering import SteeringSpec, steering_chunk
from synthetic_kinematics import random_reachable_q


@pytest.fixture(scope="module")
def poses():
    return random_reachable_q(np.random.default_rng(20), 20)


@pytest.fixture(scope="module")
def spec(policy_spec):
    return SteeringSpec.from_policy_spec(policy_spec)


def test_tool_point_agrees_with_mujoco(arm, poses):
    model = default_model()
    for q in poses:
        np.testing.assert_allclose(model.tool_position(q), arm.tool_at(q), atol=1e-12)


def test_jacobian_equals_mujoco_finite_differences(arm, poses):
    model, h = default_model(), 1e-6
    for q in poses:
        fd = np.zeros((3, 7))
        for j in range(7):
            dq = np.zeros(7)
            dq[j] = h
            fd[:, j] = (arm.tool_at(q + dq) - arm.tool_at(q - dq)) / (2 * h)
        np.testing.assert_allclose(model.jacobian(q), fd, atol=1e-6, rtol=0)


def run_steering(arm, spec, q0, direction, vector, magnitude, seconds=1.0):
    """Closed loop at 15 Hz, as the service runs: each period, steer from the measured q."""
    arm.reset(q0)
    start, scales = arm.tool(), []
    for _ in range(int(round(seconds * robot.CONTROL_HZ))):
        chunk, scale = steering_chunk(direction, vector, magnitude, arm.q, 0.0, spec)
        scales.append(scale)
        arm.step(chunk[0, :7])
    return arm.tool() - start, float(np.mean(scales))


@pytest.mark.parametrize("magnitude", [0.5, 1.0])
def test_steering_moves_tool_in_commanded_direction(arm, spec, poses, magnitude):
    for q0 in poses:
        for name, u in messages.DIRECTION_VECTORS.items():
            moved, scale = run_steering(arm, spec, q0, name, None, magnitude)
            u = np.asarray(u)
            cosine = moved @ u / np.linalg.norm(moved)
            speed = np.linalg.norm(moved) / 1.0
            assert cosine >= 0.98, (name, q0, cosine)
            # the message reports any slow-down (limits, damping, action range) in speed_scale
            assert abs(speed - magnitude * scale) <= 0.1 * magnitude * scale, (name, speed, scale)
            if scale < 1.0:
                assert scale > 0.0


def test_continuous_vectors(arm, spec, poses):
    rng = np.random.default_rng(5)
    for q0 in poses:
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        moved, scale = run_steering(arm, spec, q0, None, u, 0.5)
        assert moved @ u / np.linalg.norm(moved) >= 0.98
        assert abs(np.linalg.norm(moved) - 0.5 * scale) <= 0.05 * scale


def test_unreachable_speed_is_scaled_and_reported(arm, spec):
    q0 = robot.HOME_Q
    moved, scale = run_steering(arm, spec, q0, "forward", None, 2.0, seconds=0.4)
    assert scale < 1.0
    assert moved @ np.array([1.0, 0, 0]) / np.linalg.norm(moved) >= 0.98
    assert abs(np.linalg.norm(moved) / 0.4 - 2.0 * scale) <= 0.1 * 2.0 * scale
