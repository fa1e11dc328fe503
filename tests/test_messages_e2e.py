"""Two real processes exchange every message type over a real Zenoh router."""

import queue
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tokensteer_proto import codec
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import (
    ActionChunk, EpisodeCommand, EpisodeEvent, MESSAGE_TYPES, Observation, PolicySpec,
)
from tokensteer_proto.testing import sample_messages, service_env, unique_namespace, wait_alive

pytestmark = pytest.mark.e2e  # starts processes over a real Zenoh router (the quick tier skips it)

REPO = Path(__file__).resolve().parents[1]

PUBSUB_KEYS = {  # message type -> home key (the echo service listens there)
    "RawIntentSample": lambda k: k.intent_raw("replay"),
    "DirectionIntent": lambda k: k.intent_direction,
    "SteeringTokens": lambda k: k.steering_tokens,
    "RobotState": lambda k: k.robot_state,
    "DecodeTrace": lambda k: k.policy_trace,
    "SteeringControl": lambda k: k.policy_control,
    "EpisodeEvent": lambda k: k.sim_events,
    "ServiceHealth": lambda k: k.health("probe", "p"),
}


@pytest.fixture
def echo(router, namespace):
    out_ns = unique_namespace("echo-out")
    proc = subprocess.Popen([sys.executable, str(REPO / "tests/support/echo_service.py")],
                            env=service_env(router, namespace, "echo-1", TOKENSTEER_ECHO_TO=out_ns))
    yield Keys(namespace), Keys(out_ns)
    proc.terminate()
    assert proc.wait(timeout=15) == 0


def test_every_message_type_crosses_processes(client, echo):
    keys_in, keys_out = echo
    wait_alive(client, keys_in.alive("echo"))
    received: queue.Queue = queue.Queue()
    subs = [client.declare_subscriber(f"{keys_out.prefix}/**", lambda s: received.put((str(s.key_expr), s.payload.to_bytes())))]
    # the subscription has reached the router once a probe comes back (an explicit wait, not a fixed sleep);
    # the probe is one of the messages sent below, so a late echo of it only repeats what arrives anyway
    probe = next(m for m in sample_messages() if m.TYPE in PUBSUB_KEYS)
    deadline = time.monotonic() + 30
    while received.empty():
        assert time.monotonic() < deadline, "no echo of the probe within 30 s"
        client.put(PUBSUB_KEYS[probe.TYPE](keys_in), codec.encode(probe))
        time.sleep(0.1)
    while not received.empty():
        received.get()
    sent = {}
    for msg in sample_messages():
        if msg.TYPE in PUBSUB_KEYS:
            key = PUBSUB_KEYS[msg.TYPE](keys_in)
            client.put(key, codec.encode(msg))
            sent[(PUBSUB_KEYS[msg.TYPE](keys_out), msg.seq)] = msg
    got = {}
    deadline = time.monotonic() + 10
    while len(got) < len(sent) and time.monotonic() < deadline:
        try:
            key, payload = received.get(timeout=0.5)
        except queue.Empty:
            continue
        model = next(m for m in MESSAGE_TYPES if PUBSUB_KEYS.get(m.TYPE, lambda k: None)(keys_out) == key)
        msg = codec.decode(payload, model)
        got[(key, msg.seq)] = msg
    assert got.keys() == sent.keys()
    for k, msg in sent.items():
        assert codec.encode(got[k]) == codec.encode(msg)

    # Query/reply types: Observation -> ActionChunk, EpisodeCommand -> EpisodeEvent, () -> PolicySpec.
    obs = next(m for m in sample_messages() if isinstance(m, Observation))
    chunk = _ask(client, keys_in.policy_infer, obs, ActionChunk)
    assert chunk.valid and chunk.step == obs.step and np.allclose(chunk.actions, obs.step / 100.0)
    cmd = next(m for m in sample_messages() if isinstance(m, EpisodeCommand))
    assert _ask(client, keys_in.sim_episode, cmd, EpisodeEvent).episode_id == f"{cmd.task}-{cmd.seed}"
    assert _ask(client, keys_in.policy_spec, None, PolicySpec).horizon == 10
    for s in subs:
        s.undeclare()


def _ask(session, key, request, model):
    for reply in session.get(key, payload=None if request is None else codec.encode(request), timeout=5.0):
        assert reply.ok is not None, reply.err.payload.to_string()
        return codec.decode(reply.ok.payload.to_bytes(), model)
    raise AssertionError(f"no reply on {key}")


def test_malformed_query_gets_an_error_reply_and_the_service_lives(client, echo):
    keys_in, _ = echo
    wait_alive(client, keys_in.alive("echo"))
    replies = list(client.get(keys_in.policy_infer, payload=b"\x93garbage", timeout=5.0))
    assert replies and replies[0].err is not None and replies[0].err.payload.to_string().startswith("DecodeError: ")
    obs = next(m for m in sample_messages() if isinstance(m, Observation))
    assert _ask(client, keys_in.policy_infer, obs, ActionChunk).valid


def test_namespaces_do_not_hear_each_other(router, client):
    """Two echo services on one router in different namespaces: each answers only its own."""
    a, b = unique_namespace("a"), unique_namespace("b")
    procs = [subprocess.Popen([sys.executable, str(REPO / "tests/support/echo_service.py")],
                              env=service_env(router, ns, "echo-1", TOKENSTEER_ECHO_TO=unique_namespace("sink")))
             for ns in (a, b)]
    try:
        for ns in (a, b):
            wait_alive(client, Keys(ns).alive("echo"))
        assert len(list(client.liveliness().get(Keys(a).alive(), timeout=1.0))) == 1
        obs = next(m for m in sample_messages() if isinstance(m, Observation))
        replies = [r for r in client.get(Keys(a).policy_infer, payload=codec.encode(obs), timeout=2.0)]
        assert len(replies) == 1  # only a's echo answered
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=15)
