"""Interactive steering: a change of the steering command cuts the open-loop chunk short."""

from __future__ import annotations

import time

import numpy as np
import pytest
from tokensteer_proto import codec
from tokensteer_proto.messages import DIRECTION_VECTORS, SteeringRelease, SteeringTokens
from tokensteer_proto.settings import ServiceSettings, ZenohSettings
from tokensteer_proto.testing import unique_namespace, wait_until

from tokensteer_sim.interrupt import SteeringWatch
from tokensteer_sim.service import SimService
from tokensteer_sim.settings import SimSettings

from .fakes import FakePolicy, constant_chunk
from .test_service import Client, wait_until_seen


def tokens(direction: str = "left", magnitude: float = 0.5, stamp: float | None = None, ttl: float = 0.3,
           episode_id: str | None = None, seq: int = 1) -> SteeringTokens:
    now = time.time() if stamp is None else stamp
    return SteeringTokens(stamp=now, seq=seq, sender="kinematics.t", ids=np.array([1, 2], dtype=np.int64),
                          chunk=np.zeros((10, 8)), direction=direction, vector=np.array(DIRECTION_VECTORS[direction]),
                          magnitude=magnitude, q=np.zeros(7), horizon=10, spec_version="fake", episode_id=episode_id,
                          expires=now + ttl)


def release(stamp: float | None = None) -> SteeringRelease:
    return SteeringRelease(stamp=time.time() if stamp is None else stamp, seq=9, sender="kinematics.t")


def test_watch_cuts_on_start_change_release_and_lapse_only() -> None:
    w, t = SteeringWatch(), 1000.0
    assert w.tokens(tokens("left", stamp=t))                  # starts
    assert not w.tokens(tokens("left", stamp=t + 0.07))  # a re-send from fresh state
    assert w.tokens(tokens("forward", stamp=t + 0.1))     # changes direction
    assert w.tokens(tokens("forward", 1.0, stamp=t + 0.2))  # changes speed
    assert w.release(release(t + 0.3))                            # released
    assert not w.release(release(t + 0.4))                        # nothing was in force
    assert w.tokens(tokens("forward", 1.0, stamp=t + 0.5))
    assert w.tokens(tokens("forward", 1.0, stamp=t + 2.0))  # made after the previous ones expired: a new start
    assert not w.tokens(tokens("forward", 1.0, stamp=t + 2.05))  # however late the sim handles it
    w.reset()
    assert w.command is None


@pytest.fixture(params=[True, False], ids=["interrupt", "chunk-boundary"])
def rig(request):
    """A 15 Hz sim executing 8 of each chunk, with or without the interrupt, a fake policy and a client."""
    ns = unique_namespace("simint")
    sim = SimService(SimSettings(namespace=ns, zenoh=ZenohSettings(listen=["tcp/127.0.0.1:0"]), width=32, height=32,
                                 real_time=True, execute_steps=8, chunk_timeout_s=1.0, view_hz=0,
                                 interrupt_on_steering=request.param))
    with sim:
        loc = sim.listen_locators()
        with FakePolicy(ServiceSettings(namespace=ns, zenoh=ZenohSettings(connect=loc)), constant_chunk(0.3)) as policy:
            client = Client(sim.keys, loc)
            wait_until_seen(sim, "policy")
            yield sim, policy, client, request.param
            client.close()


def _executed(client: Client, episode_id: str) -> int:
    """Steps of `episode_id` the sim has reported executing an action (not holding)."""
    return sum(1 for s in list(client.states) if s.episode_id == episode_id and not s.holding)


def test_a_steering_change_asks_for_a_chunk_at_once(rig) -> None:
    sim, policy, client, interrupt = rig
    started = client.command(action="start", task="block_bowl", seed=0, max_steps=40)
    ep = started.episode_id
    put = lambda msg: client.session.put(msg_key(sim, msg), codec.encode(msg))  # noqa: E731
    wait_until(lambda: _executed(client, ep) >= 2)      # a few actions into the first 8-action chunk
    put(tokens("left", episode_id=ep, ttl=5.0))  # long-lived: a loaded machine never sees it lapse
    if interrupt:  # (without the interrupt the sim does not listen to steering at all)
        wait_until(lambda: len(policy.observations) >= 2, message="the steering start asked for no chunk")
    handled = sim.counters.snapshot().get("in", 0)
    put(tokens("left", episode_id=ep, seq=2, ttl=5.0))  # the same command re-sent: no new chunk
    put(tokens("left", episode_id="another-episode", seq=3, magnitude=1.0, ttl=5.0))  # not ours: ignored
    if interrupt:  # both taken in (and, by the counters below, neither cut the chunk)
        wait_until(lambda: sim.counters.snapshot().get("in", 0) >= handled + 2)
    put(release())
    client.wait_for("timeout")
    steps = [o.step for o in policy.observations]
    counters = sim.counters.snapshot()
    if interrupt:
        assert steps[0] == 0 and 0 < steps[1] < 8, steps    # cut short a few actions in
        assert steps[1] <= steps[2] < steps[1] + 8, steps   # and again on release
        assert counters.get("interrupts_steering") == 1 and counters.get("interrupts_release") == 1
    else:
        # the paper's chunk boundary, whatever the steering does (a late reply may add a held step in between)
        assert steps[0] == 0 and all(b - a >= 8 for a, b in zip(steps, steps[1:])), steps
        assert not any(k.startswith("interrupts") for k in counters)


def msg_key(sim: SimService, msg) -> str:
    return sim.keys.steering_release if isinstance(msg, SteeringRelease) else sim.keys.steering_tokens
