"""Hostile input at every boundary of a running deployment.

- >= 10,000 malformed payloads on every key a service subscribes to or serves (read from the
  services' own heartbeats) and on the launcher's: no process dies, every payload is counted
  (rejected, or superseded/dropped unread by a bounded queue), every query is answered with an
  error, and nothing moves;
- a flood at the maximum message size: memory stays bounded (peak RSS measured);
- schema-valid but hostile messages — steering tokens with out-of-vocabulary ids, another spec,
  the wrong shape, expired, from the future, valid for a day, replayed; intents stamped long ago
  or far ahead; episode commands for unknown tasks — are refused and never steer the arm;
- a hostile "policy" answering with wrong-length, non-finite or out-of-range chunks: the arm holds.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from tokensteer_proto.settings import startup_timeout_s
import zenoh

from tokensteer_proto import codec
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import (
    DirectionIntent, EpisodeCommand, LauncherCommand, Message, Observation, PolicySpec, RobotState, SteeringControl,
    SimTime, SteeringRelease, SteeringTokens, UserGoal,
)

from . import hostile
from .conftest import WAIT_S, Deployment, Measurements

# the first test also waits for the session's deployment to start (up to the start deadline)
pytestmark = [pytest.mark.e2e, pytest.mark.timeout(startup_timeout_s() + 300)]

SERVICES = ("kinematics", "intent", "policy", "sim")


def models(keys: Keys) -> dict[str, type[Message]]:
    """What each key a service listens on or serves expects (None-payload queries take the spec's model)."""
    return {keys.intent_direction: DirectionIntent, keys.policy_spec: PolicySpec, keys.robot_state: RobotState,
            keys.policy_control: SteeringControl, keys.steering_tokens: SteeringTokens, keys.steering_release: SteeringRelease,
            keys.policy_infer: Observation, keys.user_goal: UserGoal, keys.clock: SimTime,
            **{keys.clock_sync(s): SimTime for s in SERVICES},
            keys.sim_episode: EpisodeCommand, keys.launcher: LauncherCommand}


def _boundaries(d: Deployment) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """(subscribed keys, served keys) per service, as their heartbeats declare them, plus the launcher's."""
    t = time.time()
    beats = {}
    d.wait_for(lambda: beats.update({h.service: h for h in d.health.since(t)}) or set(SERVICES) <= set(beats), WAIT_S, "no heartbeats")
    # the policy declares every robot's keys (robot/*): the flood goes to this deployment's robot's
    every, mine = d.keys.every_robot.robot_prefix + "/", d.keys.robot_prefix + "/"
    subs = {s: [k.replace(every, mine) for k in beats[s].keys] for s in SERVICES}
    served = {s: [k.replace(every, mine) for k in beats[s].served] for s in SERVICES} | {"launcher": [d.keys.launcher]}
    return subs, served


def _counted(counters: dict[str, int]) -> int:
    return sum(counters.get(k, 0) for k in ("rejected", "superseded", "dropped", "busy", "unanswered"))


def _rss_kib(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM = peak RSS) of a process, KiB."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    return int(fields["VmRSS"].split()[0]), int(fields["VmHWM"].split()[0])


def _ask_all(session: zenoh.Session, key: str, payloads: list[bytes], timeout_s: float = 30.0) -> list[str]:
    """Send every query at once; the answers ("ok" or the error text), one per query."""
    answers: list[str] = []
    closed: list[int] = []
    handler = zenoh.handlers.Callback(lambda r: answers.append("ok" if r.ok is not None else r.err.payload.to_string()),
                                      lambda: closed.append(1))
    for i, payload in enumerate(payloads):
        session.get(key, handler, payload=payload, timeout=timeout_s)
        if i % 100 == 99:
            time.sleep(0.01)
    Deployment.wait_for(lambda: len(closed) == len(payloads), timeout_s + 10, f"queries on {key} never closed")
    return answers


def test_ten_thousand_malformed_messages_on_every_key(deployment: Deployment, measured: Measurements) -> None:
    d = deployment
    d.command(action="stop")  # idle: any motion or episode now would be the flood's doing
    pids = {s: d.pid(s) for s in SERVICES}
    subs, served = _boundaries(d)
    expect = models(d.keys)
    boundaries = [(s, k) for s, ks in subs.items() for k in ks] + [(s, k) for s, ks in served.items() for k in ks]
    assert {k for _, k in boundaries} <= set(expect), "a service listens on a key this test does not know"
    per_key = -(-10_000 // len(boundaries))
    t0 = time.time()
    before = {s: d.counters(s, t0) for s in SERVICES}
    launcher_before = d.launcher.rejected
    sent: dict[str, int] = dict.fromkeys([*SERVICES, "launcher"], 0)
    kinds: set[str] = set()
    answers: list[str] = []
    for n, (service, key) in enumerate(boundaries):
        batch = list(hostile.payloads(expect[key], per_key, seed=n))
        kinds |= {kind for kind, _ in batch}
        if key in subs.get(service, []):
            for i, (_, payload) in enumerate(batch):
                # BLOCK: the network must deliver every payload, so that the service's count can be checked
                d.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                if i % 50 == 49:
                    time.sleep(0.002)  # paced like a fast sender, so most are decoded and rejected, not superseded
        else:
            answers += _ask_all(d.session, key, [p for _, p in batch])
        sent[service] += len(batch)
    t1 = time.time()
    # each service's counters once its backlog is worked through: every payload sent counted
    after = {s: d.counters_until(s, lambda c, s=s: _counted(c) - _counted(before[s]) >= sent[s], t1) for s in SERVICES}
    total = sum(sent.values())
    assert total >= 10_000
    for s in SERVICES:
        assert d.running(s) and d.pid(s) == pids[s], f"{s} died under the flood"
        assert after[s].get("errors", 0) == before[s].get("errors", 0), f"{s} had handler errors"
        assert _counted(after[s]) - _counted(before[s]) >= sent[s], (s, sent[s], before[s], after[s])
    assert answers and "ok" not in answers  # every malformed query got an error, none a result
    assert all(a.split(":", 1)[0] in ("DecodeError", "BusyError") for a in answers), {a.split(":", 1)[0] for a in answers}
    # nothing moved and no episode started
    assert not [s for s in d.states.since(t0) if s.stamp <= t1 + 1.0]
    assert not [e for e in d.events.since(t0) if e.kind == "started"]
    rejected = {s: after[s].get("rejected", 0) - before[s].get("rejected", 0) for s in SERVICES}
    unread = {s: _counted(after[s]) - _counted(before[s]) - rejected[s] for s in SERVICES}
    measured.add(f"{total} malformed payloads on {len(boundaries)} keys ({len(kinds)} kinds)",
                 "0 crashes, each rejected and counted, no motion",
                 crashes=0, rejected=rejected, superseded_or_dropped_or_busy=unread,
                 launcher_rejected=d.launcher.rejected - launcher_before, error_replies=len(answers), ok_replies=0,
                 motion=0, flood_s=round(t1 - t0, 1))


def test_a_flood_at_the_size_limit_cannot_exhaust_memory(deployment: Deployment, measured: Measurements) -> None:
    d = deployment
    d.command(action="stop")
    subs, served = _boundaries(d)
    expect = models(d.keys)
    pids = {s: d.pid(s) for s in SERVICES}
    rss_before = {s: _rss_kib(pids[s]) for s in SERVICES}
    t0 = time.time()
    for key in {k for ks in subs.values() for k in ks}:
        payload = hostile.at_limit(expect[key])
        for _ in range(24):  # 96 MiB a key: three times what one inbox may hold
            d.session.put(key, payload)
        for _ in range(4):
            d.session.put(key, hostile.oversized())
    for service, keys in served.items():
        for key in keys:
            answers = _ask_all(d.session, key, [hostile.at_limit(expect[key])] * 24 + [hostile.oversized()] * 4, timeout_s=60)
            assert "ok" not in answers
    flooded = time.time()
    for s in SERVICES:  # a heartbeat after the flood from each: its loop came round (the peak RSS is reached)
        d.counters(s, flooded)
    rss_after = {s: _rss_kib(pids[s]) for s in SERVICES}
    growth_mib = {s: round((rss_after[s][1] - rss_before[s][1]) / 1024, 1) for s in SERVICES}
    for s in SERVICES:
        assert d.running(s) and d.pid(s) == pids[s], f"{s} died under the flood"
        # an inbox holds at most 32 MiB of payloads, the query queue another 32 MiB, Zenoh a few buffers
        assert growth_mib[s] < 300, growth_mib
    measured.add("max-size flood: 24 x 4 MiB + 4 oversized per key and per queryable", "bounded memory, no crash",
                 peak_rss_mib={s: round(rss_after[s][1] / 1024) for s in SERVICES}, peak_growth_mib=growth_mib,
                 flood_s=round(time.time() - t0, 1))


def _legit_windows(d: Deployment, w: int = 2) -> set[tuple[int, ...]]:
    return {tuple(int(i) for i in t.ids[:w]) for t in d.tokens.since(0) if t.sender.startswith("kinematics.")}


def test_schema_valid_hostile_messages_never_steer(deployment: Deployment, measured: Measurements) -> None:
    d = deployment
    started = d.start_episode(seed=21)
    d.wait_for(lambda: any(tr.window_width > 0 for tr in d.traces.since(time.time() - 1)), WAIT_S, "no legit steering")
    legit = next(t for _, t in reversed(d.tokens.items) if t.sender.startswith("kinematics."))
    t0 = time.time()
    before_policy, before_kin = d.counters("policy", t0), d.counters("kinematics", t0)
    bad_ids = np.full(legit.ids.shape, 10**6, dtype=np.int64)
    hostile_ids = np.full(legit.ids.shape, 3, dtype=np.int64)

    def tokens(**changes) -> bytes:
        now = time.time()
        fields = {**legit.model_dump(), "sender": "hostile", "stamp": now, "expires": now + 0.3, "ids": hostile_ids,
                  "episode_id": started.episode_id, **changes}
        return codec.encode(SteeringTokens.model_validate(fields))

    sent = 0
    replay = codec.encode(legit)  # captured earlier, replayed after it expired
    for i in range(100):
        now = time.time()
        variants = [
            tokens(ids=bad_ids),                                                      # out of vocabulary
            tokens(spec_version="not-the-policys"),                                   # another spec
            tokens(chunk=np.zeros((5, 8)), horizon=5),                                # wrong length
            tokens(stamp=now - 10, expires=now - 9),                                  # expired
            tokens(stamp=now + 10**6, expires=now + 10**6 + 0.3),                     # from the future
            tokens(expires=now + 86_400),                                             # valid for a day
            tokens(episode_id="another-episode"),                                     # someone else's episode
            replay,
        ]
        for payload in variants:  # BLOCK: every message leaves this session (the default drops under load)
            d.session.put(d.keys.steering_tokens, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        for stamp in (now - 30.0, now + 3600.0):  # replayed / future intents, in a direction nobody asked for
            d.session.put(d.keys.intent_direction, congestion_control=zenoh.CongestionControl.BLOCK, payload=codec.encode(DirectionIntent(
                stamp=stamp, seq=i, sender="hostile", active=True, source="hostile", direction="down",
                vector=np.array([0.0, 0.0, -1.0]), magnitude=0.5, confidence=1.0)))
        sent += len(variants) + 2
        time.sleep(0.03)
    bad_commands = [EpisodeCommand.now("hostile", 1, action="start", task="nosuch"),
                    EpisodeCommand.now("hostile", 2, action="start", task="block_bowl", instruction="open the drawer")]
    replies = _ask_all(d.session, d.keys.sim_episode, [codec.encode(c) for c in bad_commands])
    assert sorted(r.split(":", 1)[0] for r in replies) == ["TaskError", "TaskError"], replies
    restart = _ask_all(d.session, d.keys.launcher, [codec.encode(LauncherCommand.now("hostile", 1, action="restart", service="nosuch"))])
    assert restart[0].startswith("LaunchError: unknown service"), restart
    t1 = time.time()
    d.wait_for(lambda: any(tr.window_width > 0 for tr in d.traces.since(t1)), WAIT_S,
               f"legit steering did not survive the hostile tokens: policy {d.counters('policy', time.time())}")
    now = time.time()  # the counters of a heartbeat after that (everything sent is in by then)
    after_policy, after_kin = d.counters("policy", now), d.counters("kinematics", now)
    windows = _legit_windows(d)
    steered = [tr for tr in d.traces.since(t0) if tr.window_width > 0]
    forced = [tuple(int(i) for i in tr.ids[tr.forced]) for tr in steered]
    assert all(f in windows for f in forced), "a steered decode forced tokens kinematics never made"
    assert not [t for t in d.tokens.since(t0) if t.direction == "down"], "a stale or future intent was steered"
    assert not [e for e in d.events.since(t0) if e.kind == "started" and e.episode_id != started.episode_id]
    delta = lambda a, b, k: a.get(k, 0) - b.get(k, 0)  # noqa: E731
    refused = {k: delta(after_policy, before_policy, k) for k in after_policy if k.startswith("steering_") and k != "steering_ok"}
    # every hostile message is refused, or dropped unread by the bounded inbox while a decode runs
    dropped = sum(delta(after_policy, before_policy, k) for k in ("dropped", "superseded"))
    # (or ignored as made before a release that arrived first: counted steering_before_release)
    accounted = sum(refused.get(k, 0) for k in ("steering_refused_future", "steering_refused_ttl", "steering_before_release"))
    assert accounted + dropped >= 200, (refused, dropped)
    assert refused.get("steering_refused_future", 0) > 0 and refused.get("steering_refused_ttl", 0) > 0
    # each hostile intent is refused as stale, or superseded unread in the latest-wins inbox (by the
    # next one, hostile or the intent service's own at 50 Hz)
    stale = delta(after_kin, before_kin, "StaleError")
    assert stale > 0 and stale + delta(after_kin, before_kin, "superseded") >= 200, {k: delta(after_kin, before_kin, k) for k in after_kin}
    d.command(action="stop")
    measured.add(f"{sent} schema-valid hostile steering tokens and intents + bad commands", "refused, never steer",
                 policy_refusals=refused, policy_dropped_unread=dropped, kinematics_stale=stale,
                 steered_decodes=len(steered), forced_not_from_kinematics=0, hostile_direction_tokens=0,
                 command_errors=len(replies) + len(restart))


def _bad_chunk(kind: str, obs: Observation, spec_version: str) -> bytes:
    """A reply to `obs` that passes the codec (or is crafted past it) but must never be executed."""
    fields = {"stamp": time.time(), "seq": 1, "sender": "hostile", "episode_id": obs.episode_id, "step": obs.step,
              "valid": True, "spec_version": spec_version}
    move = np.tile(np.r_[0.3, np.zeros(7)], (10, 1))  # what would move joint 1, if executed
    actions = {"short": move[:2], "wide": move[:, :7], "range": move * 10, "other_step": move, "other_spec": move}.get(kind)
    if kind == "nan":  # the codec refuses NaN; craft the bytes around it
        arr = np.full((10, 8), np.nan)
        m = {**fields, "actions": {"__nd__": "<f8", "s": [10, 8], "b": arr.tobytes()}}
        return msgpack.packb({"t": "ActionChunk", "m": m}, use_bin_type=True)
    if kind == "other_step":
        fields["step"] = obs.step + 1000
    if kind == "other_spec":
        fields["spec_version"] = "not-the-announced-one"
    from tokensteer_proto.messages import ActionChunk

    return codec.encode(ActionChunk.model_validate({**fields, "actions": actions}))


def test_a_hostile_policy_cannot_move_the_arm(deployment: Deployment, measured: Measurements) -> None:
    """The real policy frozen, a hostile queryable answers every observation with a chunk that
    must not be executed: each is refused and the arm holds still."""
    d = deployment
    kinds = ["short", "wide", "range", "nan", "other_step", "other_spec"]
    spec = codec.decode(next(iter(d.session.get(d.keys.policy_spec, timeout=WAIT_S))).ok.payload.to_bytes(), PolicySpec)
    served: list[str] = []

    def answer(query: zenoh.Query) -> None:
        try:
            obs = codec.decode(query.payload.to_bytes(), Observation)
            kind = kinds[len(served) % len(kinds)]
            served.append(kind)
            query.reply(query.key_expr, _bad_chunk(kind, obs, spec.spec_version))
        finally:
            query.drop()

    started = d.start_episode(seed=22)
    os.kill(d.pid("policy"), signal.SIGSTOP)
    t0 = time.time()
    before = d.counters("sim", t0)  # the real policy frozen, the impostor not yet there
    impostor = d.session.declare_queryable(d.keys.policy_infer, answer, complete=True)  # preferred over the frozen policy
    try:
        d.wait_for(lambda: len(served) >= 2 * len(kinds), WAIT_S, f"the impostor answered only {served}")
    finally:
        impostor.undeclare()
        answered = len(served)
        # the last reply reaches the sim: counted in a heartbeat after it (the policy still frozen: nothing else answers)
        after = d.counters_until("sim", lambda c: c.get("invalid_chunks", 0) > before.get("invalid_chunks", 0), time.time())
        thawed = time.time()
        os.kill(d.pid("policy"), signal.SIGCONT)
    hold = next(e for e in d.events.since(0) if e.episode_id == started.episode_id and e.kind == "hold" and e.stamp >= t0 - 2)
    # from the hold until the real policy was thawed: no step executed an action
    still = [s for s in d.states.since(t0) if s.episode_id == started.episode_id and hold.stamp < s.stamp < thawed]
    assert len(served) >= len(kinds) and set(served) == set(kinds)
    assert still and all(s.holding for s in still)
    assert all(float(np.max(np.abs(s.joint_velocity))) < 0.05 for s in sorted(still, key=lambda s: s.step)[1:])
    invalid = after.get("invalid_chunks", 0) - before.get("invalid_chunks", 0)
    late = after.get("stale_chunks", 0) - before.get("stale_chunks", 0)
    # not one chunk accepted while only the impostor answered; each reply refused, or too late (a
    # reply the starved test process sent after the sim's deadline never arrives: that query holds)
    assert after.get("chunks", 0) == before.get("chunks", 0), (before, after)
    assert invalid > 0, (answered, invalid, late)
    d.event(started.episode_id, "resumed", thawed, WAIT_S)  # the real policy, thawed, is heard again
    d.command(action="stop")
    measured.add("hostile policy replies (wrong length/width, out of range, NaN, wrong step)", "each refused; arm holds",
                 replies=answered, invalid_chunks_counted=invalid, late_chunks=late, accepted=0, moving_states=0)
