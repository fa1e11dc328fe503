"""The command path: checks, limits, binarised gripper, holds."""

from __future__ import annotations

import numpy as np
import pytest
from tokensteer_proto import robot

from tokensteer_sim.control import check_chunk
from tokensteer_sim.errors import ActionError
from tokensteer_sim.physics import Physics
from tokensteer_sim.scene import build_spec


@pytest.fixture(scope="module")
def physics() -> Physics:
    return Physics(build_spec().compile())


@pytest.mark.parametrize("bad", [
    np.r_[np.zeros(7), np.nan], np.r_[1.01, np.zeros(7)], np.r_[np.zeros(7), -1.5], np.zeros(7), np.full(8, np.inf),
])
def test_bad_action_refused_and_nothing_moves(physics: Physics, bad: np.ndarray) -> None:
    physics.reset()
    before = physics.data.qpos.copy()
    with pytest.raises(ActionError):
        physics.step(bad)
    assert np.array_equal(before, physics.data.qpos) and physics.data.time == 0.0


def test_chunk_with_one_bad_row_refused() -> None:
    chunk = np.zeros((10, 8))
    chunk[7, 2] = 3.0
    with pytest.raises(ActionError):
        check_chunk(chunk)
    assert check_chunk(np.zeros((10, 8))).shape == (10, 8)


def test_velocity_tracks_and_acceleration_limited(physics: Physics) -> None:
    physics.reset()
    action = np.r_[np.full(7, 0.8), 0.0]
    physics.step(action)
    # joint 2's acceleration limit (7.5 rad/s^2) allows at most 0.5 rad/s in one 1/15 s period
    assert physics.limiter.v[1] <= robot.JOINT_ACCELERATION_LIMIT[1] / robot.CONTROL_HZ + 1e-9
    for _ in range(4):
        physics.step(action)
    assert np.allclose(physics.arm_state().qd, 0.8, atol=0.05)


@pytest.mark.parametrize("speed", [0.5, 1.0])
def test_hold_stops_within_one_control_period(physics: Physics, speed: float) -> None:
    """Every joint moving at `speed` rad/s at once: after one held period the command is zero and the arm still."""
    physics.reset()
    for _ in range(5):
        physics.step(np.r_[np.full(7, speed), 0.0])
    physics.step(np.zeros(8), hold=True)
    assert np.all(physics.limiter.v == 0.0)
    assert np.max(np.abs(physics.arm_state().qd)) < 0.06 * speed / 0.5


def test_gripper_binarised_at_half(physics: Physics) -> None:
    physics.reset()
    for _ in range(8):
        physics.step(np.r_[np.zeros(7), 0.49])
    assert physics.arm_state().gripper < 0.02
    for _ in range(8):
        physics.step(np.r_[np.zeros(7), 0.5])
    assert physics.arm_state().gripper > 0.98


def test_tool_point_matches_shared_description(physics: Physics) -> None:
    """The tool site sits exactly robot.TOOL_OFFSET from the flange, and pinocchio agrees."""
    import pinocchio as pin

    physics.reset()
    flange = physics.data.body(robot.FLANGE_LINK)
    expected = flange.xpos + flange.xmat.reshape(3, 3) @ robot.TOOL_OFFSET
    assert np.allclose(physics.tool_pos, expected, atol=1e-12)
    model = pin.buildModelFromUrdf(str(robot.panda_description().urdf))
    data = model.createData()
    q = np.zeros(model.nq)
    q[:7] = robot.HOME_Q
    pin.framesForwardKinematics(model, data, q)
    assert np.allclose(data.oMf[model.getFrameId(robot.FLANGE_LINK)].act(robot.TOOL_OFFSET), physics.tool_pos, atol=1e-9)
