"""Service logic: which steering is injected, run-time control, spec announcements (in-process Zenoh)."""

from __future__ import annotations

import queue
import time

import numpy as np
import pytest
import zenoh

from tokensteer_policy.decoder import Sampling
from tokensteer_policy.engine import PolicyEngine
from tokensteer_policy.service import PolicyService
from tokensteer_policy.settings import PolicySettings
from tokensteer_policy.testing import constant_chunk, make_obs
from tokensteer_proto import codec, fast
from tokensteer_proto.messages import PolicySpec, SteeringControl, SteeringRelease, SteeringTokens
from tokensteer_proto.settings import ZenohSettings
from tokensteer_proto.testing import unique_namespace


@pytest.fixture(scope="module")
def engine(tiny_ckpt):
    return PolicyEngine.from_settings(PolicySettings(backend="checkpoint", checkpoint=tiny_ckpt.root, device="cpu",
                                                     spec_version="spec-a"))


def settings(**kw) -> PolicySettings:
    return PolicySettings(namespace=unique_namespace(), instance="pol-test", backend="tiny", window_width=2,
                          zenoh=ZenohSettings(listen=["tcp/127.0.0.1:0"]), **kw)


def tokens(fast_tok, *, ttl=5.0, spec="spec-a", episode="ep", seq=1, stamp=None, ids=None):
    now = time.time() if stamp is None else stamp
    return SteeringTokens(stamp=now, seq=seq, sender="kin.test", ids=fast_tok.encode(constant_chunk(1)) if ids is None else ids,
                          chunk=np.zeros((10, 8)), direction="left", vector=np.array([0.0, 1.0, 0.0]), magnitude=0.5,
                          q=np.zeros(7), horizon=10, spec_version=spec, episode_id=episode, expires=now + ttl)


def test_only_fresh_same_spec_same_episode_steering_is_used(engine, fast_tok):
    svc = PolicyService(settings(), engine)
    obs = make_obs(0, episode_id="ep")
    assert svc.usable_steering(obs) == (None, "none")
    cases = [
        (tokens(fast_tok), "ok"),
        (tokens(fast_tok, episode=None), "ok"),
        (tokens(fast_tok, ttl=0.0, stamp=time.time() - 1), "expired"),
        (tokens(fast_tok, spec="spec-b"), "other_spec"),
        (tokens(fast_tok, episode="ep-2"), "other_episode"),
        (tokens(fast_tok, ids=np.array([0, 10_000])), "bad_ids"),
    ]
    for msg, why in cases:
        svc = PolicyService(settings(), engine)  # holding nothing
        svc.on_steering(msg)
        assert svc.usable_steering(obs)[1] == why
    # forged or replayed: from the future (would outrank every later message), or valid for a day
    for msg, counter in ((tokens(fast_tok, stamp=time.time() + 3600), "steering_refused_future"),
                         (tokens(fast_tok, ttl=86_400.0), "steering_refused_ttl")):
        svc = PolicyService(settings(), engine)
        svc.on_steering(msg)
        assert svc.steering is None and svc.counters.snapshot()[counter] == 1
    # an older message never replaces a newer one
    svc = PolicyService(settings(), engine)
    new, old = tokens(fast_tok, seq=2), tokens(fast_tok, seq=1, spec="spec-b", stamp=time.time() - 0.5)
    svc.on_steering(new)
    svc.on_steering(old)
    assert svc.usable_steering(obs)[1] == "ok"
    svc.on_control(SteeringControl.now("t", 1, enabled=False))
    assert svc.usable_steering(obs) == (None, "disabled")
    svc.on_control(SteeringControl.now("t", 2, enabled=True, window_start=1, window_width=3))
    chunk = svc.on_infer(obs)
    assert chunk.valid and chunk.steered and (chunk.window_start, chunk.window_width) == (1, 3)
    assert len(svc.pending_traces()) == 1


def test_a_release_withdraws_older_tokens_only(engine, fast_tok):
    svc = PolicyService(settings(), engine)
    obs = make_obs(0, episode_id="ep")
    now = time.time()
    svc.on_steering(tokens(fast_tok, stamp=now - 0.1))
    assert svc.usable_steering(obs)[1] == "ok"
    svc.on_release(SteeringRelease(stamp=now, seq=2, sender="kin.test", episode_id="ep"))
    assert svc.usable_steering(obs) == (None, "none")          # unexpired, but released
    svc.on_steering(tokens(fast_tok, stamp=now - 0.05))          # made before the release, arrived late
    assert svc.usable_steering(obs) == (None, "none")
    svc.on_steering(tokens(fast_tok, stamp=now + 0.01))          # a new press after the release
    assert svc.usable_steering(obs)[1] == "ok"
    svc.on_release(SteeringRelease(stamp=now - 1.0, seq=3, sender="kin.test"))  # an old release drops nothing newer
    assert svc.usable_steering(obs)[1] == "ok"


def test_spec_is_announced_at_start_and_on_change(engine, tiny_ckpt):
    s = settings()
    got: queue.Queue[PolicySpec] = queue.Queue()
    with PolicyService(s, engine) as svc:
        locators = svc.listen_locators()
        conf = ZenohSettings(connect=locators).to_config()
        with zenoh.open(conf) as client:
            sub = client.declare_subscriber(svc.keys.policy_spec, lambda smp: got.put(codec.decode(smp.payload.to_bytes(), PolicySpec)))
            reply = next(iter(client.get(svc.keys.policy_spec, timeout=5)))
            first = codec.decode(reply.ok.payload.to_bytes(), PolicySpec)
            assert first.spec_version == "spec-a" and first.image_size == engine.image_size is not None
            other = PolicyEngine(engine.model, engine.codec, normalization=engine.normalization, stats=engine.stats,
                                 tokenizer_files=engine.tokenizer_files, spec_version="spec-b")
            svc.on_steering(tokens(fast.FastTokenizer.load(tiny_ckpt.fast_tokenizer)))
            assert svc.steering is not None
            svc.swap_engine(other)
            spec = got.get(timeout=5)
            assert spec.spec_version == "spec-b" and spec.tokenizer_files == engine.tokenizer_files
            reply = next(iter(client.get(svc.keys.policy_spec, timeout=5)))
            assert codec.decode(reply.ok.payload.to_bytes(), PolicySpec).spec_version == "spec-b"
            assert svc.steering is None
            sub.undeclare()


def test_valid_chunks_are_clipped_to_the_action_box_like_the_droid_runtime(engine):
    svc = PolicyService(settings(), engine)
    overshoot = np.linspace(-1.3, 1.3, 80).reshape(10, 8)
    assert np.array_equal(svc.clip(overshoot), np.clip(overshoot, -1.0, 1.0))
    assert svc.counters.snapshot()["chunks_clipped"] == 1
    inside = np.full((10, 8), 0.5)
    assert svc.clip(inside) is not None and np.array_equal(svc.clip(inside), inside)
    assert svc.counters.snapshot()["chunks_clipped"] == 1
    unclipped = PolicyService(settings(action_clip=None), engine)
    assert np.array_equal(unclipped.clip(overshoot), overshoot)
    chunk = svc.on_infer(make_obs(0, episode_id="ep"))
    assert not chunk.valid or np.all(np.abs(chunk.actions) <= 1.0)


def test_only_each_episodes_first_chunks_are_sampled(engine):
    """sample_chunks=1: an episode's first chunk is sampled, the next ones are greedy; a new episode samples again."""
    sampler = PolicyEngine(engine.model, engine.codec, normalization=engine.normalization, stats=engine.stats,
                           tokenizer_files=engine.tokenizer_files, spec_version="spec-a",
                           sampling=Sampling("sample", temperature=3.0, seed=0, chunks=1))
    svc = PolicyService(settings(steering_enabled=False), sampler)
    greedy = engine.infer(make_obs(1, episode_id="a")).result.fast_ids.tolist()
    ids = []
    for episode in ("a", "a", "a", "b"):
        svc.on_infer(make_obs(1, episode_id=episode))
        ids.append(svc.pending_traces()[-1].ids.tolist())
    assert ids[0] != greedy and ids[1] == ids[2] == greedy and ids[3] != greedy


def test_the_steering_rule_is_chosen_per_request_and_recorded_in_the_trace(engine, fast_tok):
    from tokensteer_proto.messages import SteeringRule

    # tokens fresh through three decodes, however slow the machine (60 s: the longest life the
    # policy can be told to accept; by default it refuses tokens valid for more than 5 s)
    svc = PolicyService(settings(steering_rule=SteeringRule(kind="soft", beta=2.0), steering_max_ttl_s=60.0), engine)
    svc.on_steering(tokens(fast_tok, ttl=60.0))
    obs = make_obs(0, episode_id="ep")
    chunk = svc.on_infer(obs)
    r = svc.pending_traces()[-1]
    assert chunk.valid and chunk.steered and r.rule == SteeringRule(kind="soft", beta=2.0) and not r.forced.any()
    svc.on_control(SteeringControl.now("t", 1, window_width=4, rule=SteeringRule(kind="adaptive")))
    chunk = svc.on_infer(obs)
    r = svc.pending_traces()[-1]
    assert chunk.valid and r.rule.kind == "adaptive" and r.window_width == 4 and r.forced[4:].sum() == 0
    svc.on_control(SteeringControl.now("t", 2, window_width=3))  # the default rule: the paper's fixed window
    svc.on_infer(obs)
    r = svc.pending_traces()[-1]
    assert r.rule.kind == "fixed" and r.forced[:3].all()
    trace = svc.pending_traces()[-1]
    assert trace.rule.kind == "fixed" and trace.forced[:3].all() and trace.window_width == 3


def test_each_robot_has_its_own_steering_control_and_release(engine, fast_tok):
    svc = PolicyService(settings(), engine)
    obs = make_obs(0, episode_id="ep")
    svc.on_steering(tokens(fast_tok), robot="1")
    assert svc.usable_steering(obs, robot="1")[1] == "ok"
    assert svc.usable_steering(obs, robot="0") == (None, "none") and svc.steering is None  # robot 0 was never steered
    svc.on_control(SteeringControl.now("t", 1, enabled=False), robot="0")
    assert svc.usable_steering(obs, robot="1")[1] == "ok"  # another robot's control changes nothing here
    svc.on_steering(tokens(fast_tok, seq=2), robot="2")
    svc.on_release(SteeringRelease(stamp=time.time(), seq=3, sender="kin.test"), robot="2")
    assert svc.usable_steering(obs, robot="2") == (None, "none") and svc.usable_steering(obs, robot="1")[1] == "ok"
    keys = svc.keys.for_robot("1")
    chunk = svc.on_infer(obs, key=keys.policy_infer)
    assert chunk.valid and chunk.steered and svc.on_infer(obs, key=svc.keys.for_robot("3").policy_infer).steered is False
    assert [robot for robot, *_ in svc._traces] == ["1", "3"]  # each trace goes out on its robot's key


def test_keys_of_more_robots_than_the_policy_remembers_are_refused(engine, fast_tok):
    from tokensteer_policy.service import MAX_ROBOTS

    class Inbox:  # what the policy drains: (key, message) pairs of many robots
        def drain_keyed(self):
            return [(svc.keys.for_robot(f"r{i}").steering_tokens, tokens(fast_tok, seq=i + 1)) for i in range(MAX_ROBOTS + 10)]

    svc = PolicyService(settings(), engine)
    kept = svc._robot_messages(Inbox())
    for robot, msg in kept:
        svc.on_steering(msg, robot)
    assert len(kept) == MAX_ROBOTS and len(svc._robots) == MAX_ROBOTS
    assert svc.counters.snapshot()["robots_refused"] == 10
    # a query from one more robot gets an invalid chunk saying why, and nothing is remembered
    chunk = svc.on_infer(make_obs(0), key=svc.keys.for_robot("one-too-many").policy_infer)
    assert not chunk.valid and "TooManyRobots" in chunk.reason and len(svc._robots) == MAX_ROBOTS
