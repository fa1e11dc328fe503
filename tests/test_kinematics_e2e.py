"""A real kinematics process over a real Zenoh router: direction in, decodable steering tokens out."""

from __future__ import annotations

import queue
import subprocess
import sys
import threading

import numpy as np
import pytest

from tokensteer_proto import codec, fast
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import DIRECTION_VECTORS, DirectionIntent, RobotState, ServiceHealth, SteeringRelease, SteeringTokens
from tokensteer_proto.normalize import Normalizer
from tokensteer_proto.testing import LAG_S, service_env, wait_alive, wait_until

pytest.importorskip("tokensteer_kinematics")
from tokensteer_kinematics.model import default_model  # noqa: E402
from tokensteer_kinematics.steering import steering_chunk  # noqa: E402
from synthetic_kinematics import random_reachable_q, synthetic_policy_spec  # noqa: E402

pytestmark = pytest.mark.e2e  # starts processes over a real Zenoh router (the quick tier skips it)


@pytest.fixture
def kinematics(router, namespace):
    proc = subprocess.Popen([sys.executable, "-m", "tokensteer_kinematics"],
                            env=service_env(router, namespace, "kin-1", TOKENSTEER_TTL_S="0.5"))
    yield Keys(namespace)
    proc.terminate()
    assert proc.wait(timeout=15) == 0


def test_direction_comes_back_as_tokens_that_decode_to_the_joint_velocity_chunk(client, kinematics):
    keys = kinematics
    spec = synthetic_policy_spec(seed=1, n=600, spec_version="e2e-1")
    served = []
    qable = client.declare_queryable(keys.policy_spec, lambda q: (served.append(1), q.reply(q.key_expr, codec.encode(spec))))
    got: queue.Queue[SteeringTokens] = queue.Queue()
    sub = client.declare_subscriber(keys.steering_tokens, lambda s: got.put(codec.decode(s.payload.to_bytes(), SteeringTokens)))
    released: list[SteeringRelease] = []
    release_sub = client.declare_subscriber(keys.steering_release, lambda s: released.append(codec.decode(s.payload.to_bytes(), SteeringRelease)))
    beats: list[ServiceHealth] = []
    health_sub = client.declare_subscriber(keys.health("kinematics"), lambda s: beats.append(codec.decode(s.payload.to_bytes(), ServiceHealth)))
    q = random_reachable_q(np.random.default_rng(4), 1)[0]
    stop = threading.Event()

    def sim() -> None:  # RobotState at 15 Hz
        seq = 0
        while not stop.is_set():
            seq += 1
            client.put(keys.robot_state, codec.encode(RobotState.now(
                "sim.e2e", seq, episode_id="ep-e2e", joint_position=q, joint_velocity=np.zeros(7), gripper_position=0.0,
                ee_position=np.zeros(3), ee_quat=np.array([1.0, 0, 0, 0]))))
            stop.wait(1 / 15)

    thread = threading.Thread(target=sim, daemon=True)
    thread.start()
    try:
        wait_alive(client, keys.alive("kinematics"))
        wait_until(lambda: served, message="the service never asked for the policy spec")
        wait_until(lambda: any(b.state == "ok" for b in beats), message="kinematics never had the spec")  # its heartbeat says so
        tokenizer, norm, model = fast.load_blob(dict(spec.tokenizer_files)), Normalizer.from_spec(spec), default_model()
        for seq, (name, u) in enumerate(DIRECTION_VECTORS.items(), start=1):
            client.put(keys.intent_direction, codec.encode(DirectionIntent.now(
                "intent.e2e", seq, active=True, source="e2e", direction=name, vector=np.array(u), magnitude=0.5, confidence=1.0)))
            tokens = got.get(timeout=LAG_S)
            while tokens.direction != name:
                tokens = got.get(timeout=LAG_S)
            assert tokens.spec_version == "e2e-1" and tokens.expires == pytest.approx(tokens.stamp + 0.5)
            decoded = norm.unnormalize(tokenizer.decode(tokens.ids, spec.horizon, spec.action_dim))
            intended, scale = steering_chunk(name, None, 0.5, q, 0.0, spec)
            assert tokens.speed_scale == pytest.approx(scale)
            np.testing.assert_allclose(tokens.chunk, intended, atol=1e-12)
            # decoded = intended up to FAST quantisation; the tool moves the intended way
            assert np.max(np.abs(decoded - intended)) < 0.05
            moved = model.jacobian(q) @ decoded[0, :7]
            assert moved @ np.asarray(u) / np.linalg.norm(moved) > 0.98
        client.put(keys.intent_direction, codec.encode(DirectionIntent.now("intent.e2e", 99, active=False, source="e2e")))
        wait_until(lambda: released, message="the release was never announced")
        while not got.empty():  # tokens made before the release came before it (one sender, in order)
            got.get_nowait()
        after = released[0].stamp
        wait_until(lambda: any(b.stamp > after for b in beats))  # the service went on (a heartbeat after it)
        assert got.empty(), "tokens kept coming after the intent was released"
    finally:
        stop.set()
        thread.join(timeout=2)
        sub.undeclare()
        release_sub.undeclare()
        health_sub.undeclare()
        qable.undeclare()
