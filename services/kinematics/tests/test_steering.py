"""Steering library: direction checks, pseudo-inverse, limits, chunk, tokens, spec checks."""

from __future__ import annotations

import numpy as np
import pytest

from tokensteer_proto import fast, robot
from tokensteer_proto.errors import IntentError, SpecMismatchError, TokenizationError
from tokensteer_proto.messages import NormStats
from tokensteer_kinematics.model import default_model
from tokensteer_kinematics.steering import (
    Limits, SteeringSpec, damped_pinv, joint_velocity, resolve_direction, steering_chunk, steering_tokens,
)
from synthetic_kinematics import random_reachable_q

HORIZON_S = 10 / robot.CONTROL_HZ


@pytest.fixture(scope="module")
def spec(policy_spec):
    return SteeringSpec.from_policy_spec(policy_spec)


@pytest.mark.parametrize("direction,vector", [
    (None, None), ("sideways", None), (None, [np.nan, 0, 0]), (None, [0, 0, 0]), (None, [1, 0]),
    ("left", [1.0, 0, 0]), (None, [np.inf, 0, 1]),
])
def test_bad_directions_raise_intent_error(direction, vector):
    with pytest.raises(IntentError):
        resolve_direction(direction, None if vector is None else np.array(vector, dtype=float))


@pytest.mark.parametrize("kwargs", [
    {"magnitude": 0.0}, {"magnitude": np.nan}, {"magnitude": 3.0}, {"q": np.zeros(6)},
    {"q": np.full(7, np.nan)}, {"gripper": 1.5}, {"gripper": np.nan},
])
def test_bad_inputs_raise_intent_error(spec, kwargs):
    args = {"magnitude": 0.5, "q": robot.HOME_Q, "gripper": 0.0, **kwargs}
    with pytest.raises(IntentError):
        steering_chunk("up", None, args["magnitude"], args["q"], args["gripper"], spec)


def test_named_direction_and_vector_agree():
    u, name = resolve_direction("left", np.array([0.0, 2.0, 0.0]))
    assert name == "left" and np.allclose(u, [0, 1, 0])


def test_damped_pinv_is_exact_away_from_singularities_and_bounded_at_them():
    model = default_model()
    for q in random_reachable_q(np.random.default_rng(0), 10):
        jac = model.jacobian(q)
        np.testing.assert_allclose(damped_pinv(jac, 0.05, 0.05), np.linalg.pinv(jac), atol=1e-10)
    rng = np.random.default_rng(0)
    u, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    vt = np.linalg.qr(rng.normal(size=(7, 3)))[0].T
    for sigma_min in (1e-9, 1e-3, 0.02):
        jac = u @ np.diag([0.8, 0.4, sigma_min]) @ vt
        pinv = damped_pinv(jac, 0.05, 0.05)
        assert np.all(np.isfinite(pinv))
        assert np.linalg.norm(pinv, 2) <= 1 / (2 * 0.05 * np.sqrt(1 - (sigma_min / 0.05) ** 2)) + 1e-9
    # damping grows as sigma_min falls: the gain along the weak direction shrinks toward 0
    gains = [np.linalg.norm(damped_pinv(u @ np.diag([0.8, 0.4, s]) @ vt, 0.05, 0.05) @ u[:, 2])
             for s in (0.04, 0.01, 1e-4)]
    assert gains[0] > gains[1] > gains[2] and gains[2] < 0.05


def test_exact_cartesian_velocity_when_feasible():
    model = default_model()
    for q in random_reachable_q(np.random.default_rng(1), 10):
        v = np.array([0.05, -0.03, 0.02])
        np.testing.assert_allclose(model.jacobian(q) @ joint_velocity(model, q, v, HORIZON_S), v, atol=1e-9)


def test_velocity_limits_scale_the_whole_vector():
    model = default_model()
    for q in random_reachable_q(np.random.default_rng(2), 10):
        v = np.array([0.0, 2.0, 0.0])
        qd = joint_velocity(model, q, v, HORIZON_S)
        assert np.all(np.abs(qd) <= model.velocity_limit + 1e-9)
        moved = model.jacobian(q) @ qd
        assert moved @ v / (np.linalg.norm(moved) * 2.0) > 0.99


def test_position_limits_hold_over_the_horizon():
    model = default_model()
    limits = Limits()
    rng = np.random.default_rng(3)
    for q in random_reachable_q(rng, 30, margin=0.0):
        # push one joint right up to its limit, then steer in random directions
        j = rng.integers(7)
        q = q.copy()
        q[j] = model.upper[j] - 0.03 if rng.random() < 0.5 else model.lower[j] + 0.03
        v = rng.normal(size=3)
        v *= 0.5 / np.linalg.norm(v)
        qd = joint_velocity(model, q, v, HORIZON_S, limits)
        end = q + qd * HORIZON_S
        assert np.all(end <= np.maximum(model.upper - limits.position_margin, q) + 1e-9)
        assert np.all(end >= np.minimum(model.lower + limits.position_margin, q) - 1e-9)


def test_chunk_shape_gripper_and_constant_rows(spec):
    chunk, scale = steering_chunk("up", None, 0.5, robot.HOME_Q, 0.7, spec)
    assert chunk.shape == (spec.horizon, spec.action_dim)
    assert np.all(chunk == chunk[0]) and np.all(chunk[:, 7] == 0.7)
    assert scale == pytest.approx(1.0)
    np.testing.assert_allclose(default_model().jacobian(robot.HOME_Q) @ chunk[0, :7], [0, 0, 0.5], atol=1e-9)


def test_tokens_decode_to_the_chunk(spec):
    msg = steering_tokens("left", None, 0.5, robot.HOME_Q, 1.0, spec, sender="t", seq=3, ttl_s=0.25,
                          episode_id="ep-1", now=100.0)
    assert (msg.spec_version, msg.horizon, msg.direction, msg.episode_id) == (spec.version, 10, "left", "ep-1")
    assert msg.expires == pytest.approx(100.25) and np.allclose(msg.vector, [0, 1, 0])
    decoded = spec.normalizer.unnormalize(spec.tokenizer.decode(msg.ids))
    # quantisation: <= sqrt(H)*0.5/scale in normalised units, times the (q99-q01)/2 range
    step = np.sqrt(10) * 0.5 / spec.tokenizer.scale * (spec.normalizer.unnormalize(np.ones(8)) - spec.normalizer.unnormalize(np.zeros(8)))
    assert np.all(np.abs(decoded - msg.chunk) <= step + 1e-12)


def test_fit_range_keeps_direction_instead_of_clipping(policy_spec):
    narrow = policy_spec.model_copy(update={"stats": NormStats(q01=np.r_[np.full(7, -0.1), 0.0], q99=np.r_[np.full(7, 0.1), 1.0])})
    spec = SteeringSpec.from_policy_spec(narrow)
    chunk, scale = steering_chunk("forward", None, 0.5, robot.HOME_Q, 0.0, spec)
    normalised = spec.normalizer.normalize(chunk, clip=False)
    assert np.all(np.abs(normalised[:, :7]) <= 1.0 + 1e-9) and 0.0 < scale < 0.5
    moved = default_model().jacobian(robot.HOME_Q) @ chunk[0, :7]
    assert moved[0] / np.linalg.norm(moved) > 0.999


def test_spec_checks(policy_spec):
    with pytest.raises(SpecMismatchError):
        SteeringSpec.from_policy_spec(policy_spec.model_copy(update={"action_dim": 7}))
    with pytest.raises(SpecMismatchError, match="at 10.0 Hz"):  # the robot's rate, as the sim asks
        SteeringSpec.from_policy_spec(policy_spec.model_copy(update={"control_hz": 10.0}))
    with pytest.raises(TokenizationError):
        SteeringSpec.from_policy_spec(policy_spec.model_copy(update={"tokenizer_files": {"tokenizer.json": b"{}"}}))
    other = fast.FastTokenizer.fit(np.zeros((4, 5, 8)), vocab_size=200)
    with pytest.raises(SpecMismatchError):
        SteeringSpec.from_policy_spec(policy_spec.model_copy(update={"tokenizer_files": other.to_blob()}))


@pytest.fixture(scope="module")
def byte_level_spec(policy_spec, tmp_path_factory):
    """The synthetic spec with a stand-in for the public FAST tokenizer (byte-level BPE, public
    layout, null shape in its config) fitted on its normalised chunks, as a policy would announce it."""
    pytest.importorskip("transformers")
    from synthetic_kinematics import smooth_raw_chunks
    from tokensteer_proto.fast_standin import build_public_standin
    from tokensteer_proto.normalize import Normalizer

    norm = Normalizer.from_spec(policy_spec)
    data = norm.normalize(smooth_raw_chunks(np.random.default_rng(1), 400, 10))
    data = np.concatenate([data, np.ones((2, 10, 8)), -np.ones((2, 10, 8))])  # the full range, as steering uses
    root = build_public_standin(tmp_path_factory.mktemp("public_fast"), data, scale=60.0, vocab_size=450)
    return policy_spec.model_copy(update={"tokenizer_files": fast.to_blob(root), "spec_version": "byte-level-1"}), root


def test_steering_tokens_with_a_byte_level_spec_decode_to_the_chunk(byte_level_spec):
    import os

    from transformers import AutoProcessor

    spec, root = byte_level_spec
    compiled = SteeringSpec.from_policy_spec(spec)
    tok = compiled.tokenizer
    assert tok.byte_level and (tok.time_horizon, tok.action_dim) == (10, 8)
    os.environ["HF_HUB_OFFLINE"] = "1"
    public = AutoProcessor.from_pretrained(str(root), trust_remote_code=True, local_files_only=True)
    split = 0
    for i, q in enumerate(random_reachable_q(np.random.default_rng(2), 6)):
        for direction in ("left", "right", "up", "down", "forward", "back"):
            msg = steering_tokens(direction, None, 0.3 + 0.1 * i, q, float(i % 2), compiled, now=0.0)
            normalised = compiled.normalizer.normalize(msg.chunk)
            assert np.array_equal(tok.decode_coefficients(msg.ids), tok.coefficients(normalised))
            back = compiled.normalizer.unnormalize(tok.decode(msg.ids))
            width = np.asarray(spec.stats.q99) - np.asarray(spec.stats.q01)
            assert np.all(np.abs(back - msg.chunk) <= np.sqrt(10) * 0.5 / 60.0 * width / 2 + 1e-9)
            assert msg.ids.tolist() == public(normalised[None])[0]  # the public processor's own ids
            split += sum(1 for t in msg.ids if (b := tok.token_bytes()[t]) and b[-1] >= 0xC0)
    assert split > 0  # some tokens end inside a 2-byte coefficient character
