"""The kinematics service over real Zenoh (in-process): spec fetch, tokens, errors, spec changes."""

from __future__ import annotations

import queue
import time

import numpy as np
import pytest
import zenoh

from tokensteer_proto import codec, robot
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import DIRECTION_VECTORS, DirectionIntent, PolicySpec, RobotState, SteeringRelease, SteeringTokens
from tokensteer_proto.settings import ZenohSettings
from tokensteer_proto.testing import LAG_S, free_port, unique_namespace, wait_alive, wait_until
from tokensteer_kinematics.service import KinematicsService, KinematicsSettings
from tokensteer_kinematics.steering import SteeringSpec, steering_chunk


class Peer:
    """The test's side: a loopback Zenoh peer playing policy (spec), sim (state) and intent."""

    def __init__(self, spec: PolicySpec | None) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.keys = Keys(unique_namespace("kin"))
        self.session = zenoh.open(ZenohSettings(listen=[self.endpoint]).to_config())
        self.tokens: queue.Queue[SteeringTokens] = queue.Queue()
        self.sub = self.session.declare_subscriber(
            self.keys.steering_tokens, lambda s: self.tokens.put(codec.decode(s.payload.to_bytes(), SteeringTokens)))
        self.releases: queue.Queue[SteeringRelease] = queue.Queue()
        self.release_sub = self.session.declare_subscriber(
            self.keys.steering_release, lambda s: self.releases.put(codec.decode(s.payload.to_bytes(), SteeringRelease)))
        self.spec = spec
        self.queryable = self.session.declare_queryable(self.keys.policy_spec, self._answer)
        self.seq = 0

    def _answer(self, query: zenoh.Query) -> None:
        if self.spec is not None:
            query.reply(query.key_expr, codec.encode(self.spec))

    def settings(self, **kw) -> KinematicsSettings:
        return KinematicsSettings(namespace=self.keys.namespace, instance="k1", heartbeat_s=0.2,
                                  zenoh=ZenohSettings(connect=[self.endpoint]), spec_retry_s=0.2, **kw)

    def put(self, key: str, msg) -> None:
        self.session.put(key, codec.encode(msg))

    def state(self, q=robot.HOME_Q, gripper=0.0) -> None:
        self.seq += 1
        self.put(self.keys.robot_state, RobotState.now("sim.t", self.seq, episode_id="ep-7", joint_position=q,
                                                        joint_velocity=np.zeros(7), gripper_position=gripper,
                                                        ee_position=np.zeros(3), ee_quat=np.array([1.0, 0, 0, 0])))

    def intent(self, direction: str | None, magnitude: float = 0.5) -> None:
        self.seq += 1
        from tokensteer_proto.messages import DIRECTION_VECTORS

        if direction is None:
            msg = DirectionIntent.now("intent.t", self.seq, active=False, source="test")
        else:
            msg = DirectionIntent.now("intent.t", self.seq, active=True, source="test", direction=direction,
                                      vector=np.array(DIRECTION_VECTORS[direction]), magnitude=magnitude, confidence=1.0)
        self.put(self.keys.intent_direction, msg)

    def next_tokens(self, timeout: float = LAG_S) -> SteeringTokens:
        return self.tokens.get(timeout=timeout)

    def drain(self) -> list[SteeringTokens]:
        out = []
        while not self.tokens.empty():
            out.append(self.tokens.get_nowait())
        return out

    def close(self) -> None:
        self.sub.undeclare()
        self.release_sub.undeclare()
        self.queryable.undeclare()
        self.session.close()


@pytest.fixture
def peer(policy_spec):
    p = Peer(policy_spec)
    yield p
    p.close()


def test_intent_becomes_tokens_until_released(peer, policy_spec):
    with KinematicsService(peer.settings()) as svc:
        wait_alive(peer.session, peer.keys.alive("kinematics"), 10)
        assert wait_until(lambda: svc.spec is not None)
        peer.state(gripper=1.0)  # one session, one link: the state arrives before the intent after it
        peer.intent("left", 0.5)
        tokens = peer.next_tokens()
        spec = SteeringSpec.from_policy_spec(policy_spec)
        expected, scale = steering_chunk("left", None, 0.5, robot.HOME_Q, 1.0, spec)
        assert (tokens.direction, tokens.spec_version, tokens.episode_id) == ("left", policy_spec.spec_version, "ep-7")
        assert tokens.speed_scale == pytest.approx(scale) and tokens.expires == pytest.approx(tokens.stamp + 0.3)
        np.testing.assert_allclose(tokens.chunk, expected)
        decoded = spec.normalizer.unnormalize(spec.tokenizer.decode(tokens.ids))
        assert np.max(np.abs(decoded - expected)) < 0.05
        more: list[SteeringTokens] = []
        # keeps steering from fresh state while active (a fresh state at every look)
        assert wait_until(lambda: peer.state(gripper=1.0) or more.extend(peer.drain()) or len(more) >= 2, interval_s=0.07)
        assert peer.releases.empty()
        peer.intent(None)
        release = peer.releases.get(timeout=LAG_S)   # announced at once, so the policy stops injecting
        assert (release.reason, release.episode_id) == ("released", "ep-7")
        assert release.stamp >= max(t.stamp for t in [tokens, *more, *peer.drain()])
        assert svc.counters.snapshot().get("released") == 1
        # released: a new state makes no tokens. The barrier is a later intent the service must answer
        # (one session, in order): once its tokens come, the state before it was handled.
        peer.state()
        peer.intent(None)                          # a second release of nothing announces nothing
        peer.intent("right", 0.5)
        after = peer.next_tokens()
        while after.direction == "left":  # sent before the release; two keys' callbacks may deliver out of order
            assert after.stamp <= release.stamp, "tokens for the released intent after its release"
            after = peer.next_tokens()
        assert after.direction == "right" and after.stamp > release.stamp
        assert all(t.direction == "right" for t in peer.drain())
        assert svc.counters.snapshot().get("released") == 1 and peer.releases.empty()


def test_an_intent_that_goes_quiet_is_released(peer):
    with KinematicsService(peer.settings(intent_hold_s=0.3)) as svc:
        wait_alive(peer.session, peer.keys.alive("kinematics"), 10)
        assert wait_until(lambda: svc.spec is not None)
        peer.state()
        peer.intent("forward", 0.5)
        peer.next_tokens()
        assert peer.releases.get(timeout=LAG_S).reason == "expired"


def test_bad_input_is_counted_and_the_service_lives(peer):
    with KinematicsService(peer.settings(state_max_age_s=0.2)) as svc:
        wait_alive(peer.session, peer.keys.alive("kinematics"), 10)
        assert wait_until(lambda: svc.spec is not None)
        peer.intent("up")  # no robot state yet
        assert wait_until(lambda: svc.counters.snapshot().get("StaleError", 0) >= 1)
        peer.session.put(peer.keys.intent_direction, b"\x93garbage")
        assert wait_until(lambda: svc.counters.snapshot().get("rejected", 0) >= 1)  # latest-wins inbox: one at a time
        zero = codec.encode(DirectionIntent.now("x", 1, active=True, source="t", vector=np.array([0.0, 0, 1]), magnitude=0.5))
        peer.session.put(peer.keys.intent_direction, zero.replace(b"\x00\x00\x00\x00\x00\x00\xf0?", b"\x00" * 8))
        assert wait_until(lambda: svc.counters.snapshot().get("rejected", 0) >= 2)
        peer.state()
        peer.intent("down")
        assert wait_until(lambda: any(t.direction == "down" for t in peer.drain()))  # "up" may come first
        assert svc.counters.snapshot().get("errors", 0) == 0


def test_stale_or_future_intents_never_steer(peer):
    """A replayed (old) or future-stamped active intent is refused as StaleError; no tokens come of it."""
    with KinematicsService(peer.settings()) as svc:
        wait_alive(peer.session, peer.keys.alive("kinematics"), 10)
        assert wait_until(lambda: svc.spec is not None)
        peer.state()
        for n, stamp in enumerate((time.time() - 30.0, time.time() + 3600.0), 1):
            msg = DirectionIntent(stamp=stamp, seq=1, sender="replay", active=True, source="t", direction="down",
                                  vector=np.array(DIRECTION_VECTORS["down"]), magnitude=0.5, confidence=1.0)
            peer.put(peer.keys.intent_direction, msg)
            # each refused before the next is sent (a latest-wins inbox would drop an unread one)
            assert wait_until(lambda: svc.counters.snapshot().get("StaleError", 0) >= n)
        # handled and refused: no tokens came of them (the refusal is counted after the attempt)
        assert not [t for t in peer.drain() if t.direction == "down"]


def test_spec_is_fetched_late_and_replaced_when_announced(policy_spec):
    peer = Peer(None)  # the policy is not up yet
    try:
        with KinematicsService(peer.settings()) as svc:
            wait_alive(peer.session, peer.keys.alive("kinematics"), 10)
            peer.state()
            peer.intent("forward")
            assert wait_until(lambda: svc.counters.snapshot().get("SpecMismatchError", 0) >= 1)
            peer.spec = policy_spec
            assert wait_until(lambda: svc.spec is not None)
            peer.state()
            peer.intent("forward")
            assert peer.next_tokens().spec_version == policy_spec.spec_version
            newer = policy_spec.model_copy(update={"spec_version": "synthetic-2"})
            peer.put(peer.keys.policy_spec, newer)
            assert wait_until(lambda: svc.spec.version == "synthetic-2")
            bad = policy_spec.model_copy(update={"spec_version": "broken", "tokenizer_files": {"tokenizer.json": b"{}"}})
            peer.put(peer.keys.policy_spec, bad)
            assert wait_until(lambda: svc.counters.snapshot().get("TokenizationError", 0) >= 1)
            assert svc.spec.version == "synthetic-2"  # an unusable spec changes nothing
            peer.drain()
            peer.state()
            peer.intent("back")
            assert wait_until(lambda: any(t.direction == "back" and t.spec_version == "synthetic-2" for t in peer.drain()))
    finally:
        peer.close()
