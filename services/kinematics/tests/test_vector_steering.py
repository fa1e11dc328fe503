"""A continuous intent steers along its own vector: a 30-degree heading is not its nearest named direction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tokensteer_proto import fast, robot
from tokensteer_proto.messages import DIRECTION_VECTORS
from tokensteer_proto.normalize import Normalizer
from tokensteer_kinematics.model import default_model
from tokensteer_kinematics.steering import SteeringSpec, steering_tokens

POSES = [robot.HOME_Q, robot.HOME_Q + np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, 0.0])]


def heading(deg: float, axis: str = "forward", toward: str = "left") -> np.ndarray:
    """A unit vector `deg` degrees from `axis`, turned toward `toward`."""
    a, b = np.asarray(DIRECTION_VECTORS[axis]), np.asarray(DIRECTION_VECTORS[toward])
    return math.cos(math.radians(deg)) * a + math.sin(math.radians(deg)) * b


@pytest.mark.parametrize("axis,toward", [("forward", "left"), ("left", "back"), ("back", "up")])
@pytest.mark.parametrize("q", POSES, ids=["home", "offset"])
def test_a_30_degree_vector_makes_other_tokens_than_its_nearest_named_direction(policy_spec, q, axis, toward):
    spec = SteeringSpec.from_policy_spec(policy_spec)
    v = heading(30.0, axis, toward)
    nearest = max(DIRECTION_VECTORS, key=lambda n: float(np.dot(DIRECTION_VECTORS[n], v)))
    assert nearest == axis
    off = steering_tokens(None, v, 0.5, q, 0.0, spec)
    named = steering_tokens(nearest, None, 0.5, q, 0.0, spec)
    assert off.direction is None and named.direction == axis
    assert not np.array_equal(off.ids, named.ids), "the 30-degree heading was snapped to its named direction"
    # and the off-axis tokens still move the tool along the 30-degree heading, not along the axis
    tok, norm, model = fast.load_blob(dict(policy_spec.tokenizer_files)), Normalizer.from_spec(policy_spec), default_model()
    decoded = norm.unnormalize(tok.decode(off.ids, spec.horizon, spec.action_dim))
    moved = model.jacobian(q) @ decoded[0, :7]
    moved /= np.linalg.norm(moved)
    assert float(moved @ v) > 0.97
    assert float(moved @ v) > float(moved @ np.asarray(DIRECTION_VECTORS[axis])) + 0.05


def test_the_vector_speed_reaches_the_chunk(policy_spec):
    spec = SteeringSpec.from_policy_spec(policy_spec)
    v = heading(30.0)
    slow, fast_ = (steering_tokens(None, v, m, robot.HOME_Q, 0.0, spec) for m in (0.2, 0.4))
    np.testing.assert_allclose(fast_.chunk[:, :7], 2.0 * slow.chunk[:, :7], rtol=1e-9, atol=1e-12)
    assert not np.array_equal(slow.ids, fast_.ids)
