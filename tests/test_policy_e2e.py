"""A real policy process (tiny random π0-FAST) over a real Zenoh router: spec, inference, steering rules."""

from __future__ import annotations

import queue
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from tokensteer_proto import codec, fast
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import ActionChunk, DecodeTrace, PolicySpec, SteeringControl, SteeringRule, SteeringTokens
from tokensteer_proto.settings import ZenohSettings, startup_timeout_s
from tokensteer_proto.testing import LAG_S, service_env, wait_alive

# the policy's start (torch, LeRobot) may take up to the start deadline on a loaded machine
pytestmark = [pytest.mark.e2e, pytest.mark.timeout(startup_timeout_s() + 120)]

pytest.importorskip("tokensteer_policy")
from tokensteer_policy.testing import constant_chunk, make_obs  # noqa: E402


@pytest.fixture
def policy(router, namespace, tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "tokensteer_policy"],
                            env=service_env(router, namespace, "pol-1", TOKENSTEER_BACKEND="tiny",
                                            TOKENSTEER_TINY_DIR=str(tmp_path / "tiny"), TOKENSTEER_WINDOW_WIDTH="2",
                                            TOKENSTEER_MAX_LEN="120",
                                            # the steering rules are under test, not timing: a query the
                                            # starved process reaches late is still decoded, not StaleError
                                            TOKENSTEER_INFER_MAX_WAIT_S="60",
                                            # the rule decodes below send tokens valid for 60 s
                                            TOKENSTEER_STEERING_MAX_TTL_S="60"))
    keys = Keys(namespace)
    try:
        with zenoh.open(ZenohSettings(mode="client", connect=router).to_config()) as session:
            wait_alive(session, keys.alive("policy"), proc=proc)
        yield keys
    finally:
        proc.terminate()
        assert proc.wait(timeout=LAG_S) == 0  # torch's interpreter teardown took > 20 s on the loaded box


def _get(client, key, payload, model, timeout=20.0):
    for reply in client.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return codec.decode(reply.ok.payload.to_bytes(), model)
        raise AssertionError(reply.err.payload.to_bytes().decode())
    raise AssertionError(f"no reply on {key}")


def test_policy_injects_only_fresh_same_spec_same_episode_steering(client, policy):
    keys = policy
    spec = _get(client, keys.policy_spec, None, PolicySpec)
    assert (spec.horizon, spec.action_dim, spec.normalization) == (10, 8, "quantile")
    tok = fast.load_blob(dict(spec.tokenizer_files))
    ids = tok.encode(constant_chunk(3))
    traces: queue.Queue[DecodeTrace] = queue.Queue()
    sub = client.declare_subscriber(keys.policy_trace, lambda s: traces.put(codec.decode(s.payload.to_bytes(), DecodeTrace)))
    seq = iter(range(1, 1000))

    def steer(ttl=5.0, spec_version=spec.spec_version, episode="ep"):
        """Tokens made now. No wait after: this session's put reaches the policy before its next
        query, and the policy takes in steering and control before each decode."""
        made = time.time()
        msg = SteeringTokens(stamp=made, seq=next(seq), sender="kin.test", ids=ids, chunk=np.zeros((10, 8)),
                             direction="left", vector=np.array([0.0, 1.0, 0.0]), magnitude=0.5, q=np.zeros(7),
                             horizon=10, spec_version=spec_version, episode_id=episode, expires=made + ttl)
        client.put(keys.steering_tokens, codec.encode(msg))

    def infer(step=0, episode="ep"):
        obs = make_obs(step, episode_id=episode)
        chunk = _get(client, keys.policy_infer, codec.encode(obs), ActionChunk)
        trace = traces.get(timeout=10)
        while trace.step != step or trace.episode_id != episode:
            trace = traces.get(timeout=10)
        assert chunk.valid, chunk.reason  # constrained by default: always a valid chunk
        assert chunk.actions.shape == (10, 8) and trace.valid
        return chunk, trace

    try:
        chunk, trace = infer(0)
        assert not chunk.steered and not trace.forced.any()

        steer()
        chunk, trace = infer(1)
        assert chunk.steered and chunk.direction == "left" and (chunk.window_start, chunk.window_width) == (0, 2)
        assert trace.forced.tolist()[:3] == [True, True, False] and trace.ids[:2].tolist() == ids[:2].tolist()

        steer(ttl=0.0)  # the newest tokens (they supersede the fresh ones), expired the moment they were made
        chunk, trace = infer(2)
        assert not chunk.steered and not trace.forced.any()

        steer(spec_version="another-spec")
        chunk, _ = infer(3)
        assert not chunk.steered

        steer(episode="other-episode")
        chunk, _ = infer(4)
        assert not chunk.steered

        steer()
        client.put(keys.policy_control, codec.encode(SteeringControl.now("test", 1, enabled=False)))
        assert not infer(5)[0].steered
        client.put(keys.policy_control, codec.encode(SteeringControl.now("test", 2, enabled=True, window_start=1, window_width=3)))
        chunk, trace = infer(6)
        assert (chunk.window_start, chunk.window_width) == (1, 3)
        assert trace.forced.tolist()[:5] == [False, True, True, True, False]
        assert trace.ids[1:4].tolist() == ids[1:4].tolist()

        # the steering rule is chosen over Zenoh too, and the trace says which one decoded
        client.put(keys.policy_control, codec.encode(SteeringControl.now(
            "test", 3, enabled=True, window_start=0, window_width=3, rule=SteeringRule(kind="soft", beta=1e9))))
        steer(ttl=60.0)  # fresh tokens for each rule's decode, however slow the machine
        chunk, trace = infer(8)
        assert trace.rule == SteeringRule(kind="soft", beta=1e9) and chunk.steered and not trace.forced.any()
        assert trace.ids[:3].tolist() == ids[:3].tolist()  # beta -> inf: the steering tokens, chosen not forced
        client.put(keys.policy_control, codec.encode(SteeringControl.now(
            "test", 4, enabled=True, window_start=0, window_width=4, rule=SteeringRule(kind="adaptive"))))
        steer(ttl=60.0)
        chunk, trace = infer(9)
        assert trace.rule.kind == "adaptive" and (trace.window_start, trace.window_width) == (0, 4)

        # a malformed query is rejected with an error reply, and the service keeps serving
        replies = list(client.get(keys.policy_infer, payload=b"\x93garbage", timeout=10))
        assert replies and replies[0].err is not None
        assert infer(7)[0].valid
    finally:
        sub.undeclare()
