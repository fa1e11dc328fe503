"""A steered episode from a real LSL velocity stream: an outlet in another process, the lsl plugin
in the intent service, kinematics, the (tiny) policy and the sim, all over a real Zenoh router.

The stream points 30 degrees off `forward`, toward `left`: the steering tokens follow that vector
(not its nearest named direction, whose tokens differ), the policy forces them, and when the
stream vanishes mid-episode the intent is released and no steering token is made after it.
LSL stays on loopback in a session of this run's own (`tokensteer_plugin_lsl.loopback`).
"""

from __future__ import annotations

import math
import queue
import time

import numpy as np
import pytest

pytest.importorskip("tokensteer_plugin_lsl")
from tokensteer_plugin_lsl import loopback  # noqa: E402

loopback.isolate()  # before anything in this process (or its children) uses LSL

from tokensteer.client import Deployment, DeploymentSettings, IntentSetup, PolicySetup, SimSetup  # noqa: E402
from tokensteer_kinematics.steering import steering_tokens  # noqa: E402
from tokensteer_plugin_lsl.testing import Outlet  # noqa: E402
from tokensteer_proto import codec  # noqa: E402
from tokensteer_proto.messages import (DIRECTION_VECTORS, DecodeTrace, DirectionIntent, RobotState,  # noqa: E402
                                       SteeringRelease, SteeringTokens)
from tokensteer_proto.runtime import on_receive_thread  # noqa: E402
from tokensteer_proto.testing import LAG_S  # noqa: E402

HEADING = math.cos(math.radians(30)) * np.array(DIRECTION_VECTORS["forward"]) + \
    math.sin(math.radians(30)) * np.array(DIRECTION_VECTORS["left"])


def _listen(dep: Deployment, key: str, model):
    """Every message on `key` with its arrival time, taken on Zenoh's receive thread: arrival times of
    two keys compare in the order their sender published them (a Python thread per subscription, the
    default, reordered kinematics' last tokens and its release by 2 ms in an xdist run)."""
    got: queue.Queue = queue.Queue()
    sub = dep.session.declare_subscriber(key, on_receive_thread(lambda s: got.put((time.time(), codec.decode(s.payload.to_bytes(), model)))))
    return got, sub


def _drain(q: queue.Queue) -> list:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def _collect(stream, episode_id: str, until, deadline_s: float) -> tuple[list, list]:
    """Steered robot states and decode traces of the episode until `until(states, traces)` or the deadline."""
    states, traces, deadline = [], [], time.monotonic() + deadline_s
    while time.monotonic() < deadline and not until(states, traces):
        for msg in stream.drain():
            if getattr(msg, "episode_id", None) != episode_id:
                continue
            if isinstance(msg, RobotState):
                states.append(msg)
            elif isinstance(msg, DecodeTrace):
                traces.append(msg)
        time.sleep(0.05)
    return states, traces


@pytest.mark.e2e  # starts the services and LSL processes (the quick tier skips it)
@pytest.mark.timeout(600)
def test_a_30_degree_lsl_stream_steers_an_episode_along_its_own_vector_and_a_lost_stream_holds():
    name = f"e2e-velocity-{time.monotonic_ns()}"
    speed, magnitude = 0.8, 0.5  # normalized: 0.8 of the decoder's full speed, which is 0.5 m/s
    vector = ",".join(f"{speed * c:.6f}" for c in HEADING)
    options = {"lsl": {"name": name, "x": "vx", "y": "vy", "z": "vz", "resolve_timeout_s": 30}}
    settings = DeploymentSettings(intent=IntentSetup(plugins=("lsl",), plugin_options=options, magnitude=magnitude),
                                  policy=PolicySetup(tiny=True, window_start=0, window_width=2, infer_max_wait_s=30.0),
                                  # a loaded CI box decodes slowly: this test is about steering, not the
                                  # chunk deadline (tests/test_sim_watchdog.py), so late chunks still run
                                  sim=SimSetup(real_time=True, chunk_timeout_s=30.0), prefix="test-lsl")
    with Outlet("--name", name, "--vector", vector, "--rate", "250", "--seconds", "900") as outlet, \
            Deployment(settings, report=lambda line: None) as dep:
        spec = dep.policy_spec()
        tokens_q, tsub = _listen(dep, dep.keys.steering_tokens, SteeringTokens)
        intents_q, isub = _listen(dep, dep.keys.intent_direction, DirectionIntent)
        release_q, rsub = _listen(dep, dep.keys.steering_release, SteeringRelease)
        with dep.stream() as stream:
            dep.set_control(enabled=True, window_start=0, window_width=2)
            started = dep.start_episode("block_bowl", 0, max_steps=600)
            states, traces = _collect(stream, started.episode_id, lambda st, tr: (
                sum(s.steered for s in st) >= 5 and any(t.forced.any() for t in tr)), 90 + LAG_S)
            early = _drain(tokens_q)
            steering = [tok for _, tok in early]
            outlet.kill()  # the stream vanishes mid-episode
            lost_at = time.time()
            deadline, released = time.monotonic() + 10 + LAG_S, None
            while released is None and time.monotonic() < deadline:
                released = next((m for t, m in _drain(intents_q) if t >= lost_at and not m.active), None)
                time.sleep(0.02)
            assert released is not None, "the intent was not released after the stream vanished"
            _, late_traces = _collect(stream, started.episode_id, lambda st, tr: False, 4.0)
            dep.stop_episode()
        late = _drain(tokens_q)
        after = [tok for _, tok in late if tok.stamp > released.stamp + 0.05]
        releases = _drain(release_q)
        last_tokens_at = max(t for t, _ in early + late)
        for sub in (tsub, isub, rsub):
            sub.undeclare()

    # the episode was steered by the stream: steered steps, forced tokens
    assert sum(s.steered for s in states) >= 5, "no steered step: the LSL stream never steered the episode"
    assert any(t.forced.any() for t in traces), "the policy forced no steering token"
    # along the stream's own 30-degree vector and speed, not its nearest named direction
    assert steering
    for tok in steering[-5:]:
        assert tok.direction is None
        assert float(np.dot(tok.vector, HEADING)) > math.cos(math.radians(2.0))
        assert tok.magnitude == pytest.approx(speed * magnitude, rel=0.05)
        gripper = float(tok.chunk[0, 7])
        ours = steering_tokens(None, tok.vector, tok.magnitude, tok.q, gripper, spec)
        named = steering_tokens("forward", None, tok.magnitude, tok.q, gripper, spec)
        np.testing.assert_array_equal(ours.ids, tok.ids)
        assert not np.array_equal(named.ids, tok.ids), "the 30-degree stream made the named direction's tokens"
    # a vanished stream holds: released, announced to the policy, nothing steered after it
    # (it may have said so before the kill, if the loaded box stalled the stream: its last word counts)
    assert releases and max(t for t, _ in releases) >= last_tokens_at, "kinematics' last word was not a release"
    assert not after, f"{len(after)} steering tokens were made after the release"
    late = [t for t in late_traces if t.stamp > released.stamp + 2.5]
    assert not any(t.forced.any() for t in late), "a decode long after the release was still steered"
