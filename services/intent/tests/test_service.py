"""The intent service in-process over real Zenoh (loopback, private namespace), with inline plugins."""

from __future__ import annotations

import queue
import textwrap
import time
from importlib.metadata import EntryPoint

import numpy as np
import pytest
import zenoh

from tokensteer_intent.plugin import ENTRY_POINT_GROUP
from tokensteer_intent.service import IntentService, IntentSettings
from tokensteer_proto import codec
from tokensteer_proto.messages import DirectionIntent, RawIntentSample
from tokensteer_proto.settings import ZenohSettings
from tokensteer_proto.testing import LAG_S, unique_namespace, wait_heard, wait_until

MODULE = textwrap.dedent('''
    import queue
    from tokensteer_intent.plugin import IntentInput

    FEED = queue.Queue()

    class Feeder:
        """Yields whatever the test puts in FEED; None ends it; an exception instance is raised."""
        def __init__(self, options):
            self.closed = False
        def start(self, context):
            pass
        def samples(self):
            while not self.closed:
                try:
                    item = FEED.get(timeout=0.05)
                except queue.Empty:
                    continue
                if item is None:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        def close(self):
            self.closed = True

    class RefusesToStart:
        """Cannot start."""
        def __init__(self, options):
            pass
        def start(self, context):
            raise OSError("no device")
        def samples(self):
            return iter(())
        def close(self):
            pass
''')


@pytest.fixture
def feed(tmp_path, monkeypatch):
    (tmp_path / "svc_inline_plugins.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    import importlib

    mod = importlib.import_module("svc_inline_plugins")
    eps = [EntryPoint(name=n, value=v, group=ENTRY_POINT_GROUP) for n, v in [
        ("feeder", "svc_inline_plugins:Feeder"), ("refuser", "svc_inline_plugins:RefusesToStart")]]
    return mod.FEED, eps


def _settings(ns: str, plugins: str, **kw) -> IntentSettings:
    return IntentSettings(namespace=ns, instance="t1", intent_plugins=plugins, heartbeat_s=0.2,
                          zenoh=ZenohSettings(listen=["tcp/127.0.0.1:0"]), **kw)


class Listener:
    def __init__(self, svc: IntentService) -> None:
        self.session = zenoh.open(ZenohSettings(connect=svc.listen_locators()).to_config())
        self.directions: queue.Queue[tuple[float, DirectionIntent]] = queue.Queue()
        self.raw: queue.Queue[RawIntentSample] = queue.Queue()
        self._subs = [
            self.session.declare_subscriber(svc.keys.intent_direction, lambda s: self.directions.put(
                (time.time(), codec.decode(s.payload.to_bytes(), DirectionIntent)))),
            self.session.declare_subscriber(svc.keys.intent_raw(), lambda s: self.raw.put(
                codec.decode(s.payload.to_bytes(), RawIntentSample))),
        ]
        wait_heard(self.session, svc.keys, "intent")  # it knows these subscriptions

    def next_active(self, timeout=LAG_S, direction=None) -> DirectionIntent:
        deadline = time.time() + timeout
        while time.time() < deadline:
            _, msg = self.directions.get(timeout=max(0.01, deadline - time.time()))
            if msg.active and (direction is None or msg.direction == direction):
                return msg
        raise TimeoutError

    def next_released(self, timeout=LAG_S) -> DirectionIntent:
        deadline = time.time() + timeout
        while time.time() < deadline:
            _, msg = self.directions.get(timeout=max(0.01, deadline - time.time()))
            if not msg.active:
                return msg
        raise TimeoutError

    def close(self) -> None:
        self.session.close()


def test_bad_input_is_rejected_and_the_service_keeps_running(feed):
    from tokensteer_intent.plugin import IntentInput

    q, eps = feed
    with IntentService(_settings(unique_namespace(), "feeder,refuser,absent"), eps) as svc:
        listener = Listener(svc)
        try:
            assert set(svc.failed) == {"refuser", "absent"} and "no device" in svc.failed["refuser"]
            now = time.time()
            q.put(IntentInput.discrete("left", stamp=now))
            msg = listener.next_active(direction="left")
            assert msg.source == "feeder" and msg.vector.tolist() == [0.0, 1.0, 0.0] and msg.magnitude == 0.5
            raw = listener.raw.get(timeout=2)
            assert raw.source == "feeder" and raw.direction == "left" and raw.source_stamp == now
            for bad in [IntentInput.continuous([float("nan"), 0.0, 0.0], stamp=now + 0.1),
                        IntentInput.discrete("sideways", stamp=now + 0.1),
                        IntentInput.discrete("up", stamp=now - 5.0),
                        "not a sample"]:
                q.put(bad)
            q.put(IntentInput.discrete("up", stamp=now + 0.2))
            assert listener.next_active(direction="up").source == "feeder"
            assert wait_until(lambda: svc.counters.snapshot().get("rejected_intent", 0) == 4)
            q.put(IntentInput.release(stamp=now + 0.3))
            assert listener.next_released().source == "feeder"
            c = svc.counters.snapshot()
            assert c["samples_in"] == 3 and c["plugin_errors"] == 2 and c["rejected"] == 6
            assert c["directions_out"] >= 3
        finally:
            listener.close()


def test_a_raising_plugin_is_reported_and_the_service_survives(feed):
    from tokensteer_intent.plugin import IntentInput

    q, eps = feed
    with IntentService(_settings(unique_namespace(), "feeder"), eps) as svc:
        q.put(IntentInput.discrete("down"))
        q.put(RuntimeError("sensor unplugged"))
        assert wait_until(lambda: "feeder" in svc.failed)
        assert "sensor unplugged" in svc.failed["feeder"]
        assert svc.loop_alive
        assert svc.counters.snapshot()["samples_in"] == 1


def test_steady_rate_while_active_and_release_on_timeout(feed):
    from tokensteer_intent.plugin import IntentInput

    q, eps = feed
    settings = _settings(unique_namespace(), "feeder", output={"rate_hz": 20.0, "idle_rate_hz": 0.0},
                         filter={"timeout_s": 0.4})
    with IntentService(settings, eps) as svc:
        listener = Listener(svc)
        try:
            q.put(IntentInput.discrete("back"))
            first = listener.next_active(direction="back")
            t0 = time.time()
            got = []
            while time.time() - t0 < 1.0:
                try:
                    got.append(listener.directions.get(timeout=0.1))
                except queue.Empty:
                    pass
            # the service's send stamps, not arrival times: delivery may bunch two messages together
            active = [m.stamp for _, m in got if m.active]
            released = [m.stamp for _, m in got if not m.active]
            assert 5 <= len(active) <= 10            # 20 Hz re-sends until the 0.4 s timeout
            assert len(released) == 1 and 0.3 < released[0] - first.stamp < 0.45
            assert np.all(np.diff(active) > 0.03)
        finally:
            listener.close()


def test_settings_from_the_environment(monkeypatch):
    monkeypatch.setenv("TOKENSTEER_INTENT_PLUGINS", "neural_replay,keyboard")
    monkeypatch.setenv("TOKENSTEER_PLUGIN_OPTIONS__NEURAL_REPLAY__PATH", "/tmp/rec.npz")
    monkeypatch.setenv("TOKENSTEER_FILTER__DWELL_S", "0.3")
    monkeypatch.setenv("TOKENSTEER_OUTPUT__RATE_HZ", "10")
    s = IntentSettings()
    assert s.intent_plugins == "neural_replay,keyboard"
    assert s.plugin_options == {"neural_replay": {"path": "/tmp/rec.npz"}}
    assert s.filter.dwell_s == 0.3 and s.output.rate_hz == 10
    monkeypatch.setenv("TOKENSTEER_FILTER__ON_CONFIDENCE", "0.1")
    with pytest.raises(ValueError, match="off_confidence"):
        IntentSettings()


def test_oracle_user_reads_robot_state_and_episode_goal_over_zenoh():
    """The scripted plugin's simulated user, with the goal from a sim episode event."""
    import threading

    from tokensteer_proto.messages import EpisodeEvent, RobotState

    settings = _settings(unique_namespace(), "scripted", plugin_options={"scripted": {
        "mode": "oracle", "error_rate": 0.0, "burst_s": 0.3, "reaction_s": 0.05, "tolerance_m": 0.03}})
    with IntentService(settings) as svc:
        listener = Listener(svc)
        ee = [np.array([0.5, 0.0, 0.3])]
        stop = threading.Event()

        def sim() -> None:
            seq = 0
            while not stop.is_set():
                seq += 1
                listener.session.put(svc.keys.robot_state, codec.encode(RobotState.now(
                    "sim.t", seq, joint_position=np.zeros(7), joint_velocity=np.zeros(7), gripper_position=0.0,
                    ee_position=ee[0], ee_quat=np.array([1.0, 0, 0, 0]))))
                stop.wait(1 / 15)

        thread = threading.Thread(target=sim, daemon=True)
        thread.start()
        try:
            taken = svc.counters.snapshot().get("in", 0)
            wait_until(lambda: svc.counters.snapshot().get("in", 0) >= taken + 5)  # the user has seen states
            assert not any(m.active for _, m in list(listener.directions.queue))  # no goal yet: no steering
            listener.session.put(svc.keys.sim_events, codec.encode(EpisodeEvent.now(
                "sim.t", 1, episode_id="ep-1", kind="started", detail={"target_x": 0.5, "target_y": -0.3, "target_z": 0.3})))
            assert listener.next_active(direction="right").source == "scripted"
            ee[0] = np.array([0.5, -0.29, 0.3])  # arrived
            listener.next_released()
            taken = svc.counters.snapshot().get("in", 0)
            wait_until(lambda: svc.counters.snapshot().get("in", 0) >= taken + 8)  # more states seen at the goal
            assert not any(m.active for _, m in list(listener.directions.queue))  # arrived: no more steering
        finally:
            stop.set()
            listener.close()


def test_on_sim_time_a_clock_sync_answers_once_the_episode_user_has_acted():
    """Lockstep: the sim's started event, then a sync at its time; the reply comes only after the
    scripted user's press is out as a DirectionIntent. Its script runs on sim time: a second of it
    lasts 15 syncs however long they take on the wall clock, and the press carries its speed."""
    from tokensteer_proto.messages import EpisodeEvent, SimTime

    settings = _settings(unique_namespace(), "scripted", use_sim_time=True, sync_timeout_s=30.0, plugin_options={"scripted": {
        "on_episode": True, "mode": "script"}})  # a loaded machine can starve the plugin's thread for seconds
    with IntentService(settings) as svc:
        listener = Listener(svc)
        try:
            def sync(t: float, step: int) -> None:
                req = SimTime(stamp=t, seq=step + 10, sender="sim.t", time=t, step=step, episode_id="ep-1")
                replies = list(listener.session.get(svc.keys.clock_sync("intent"), payload=codec.encode(req), timeout=5.0))
                assert codec.decode(replies[0].ok.payload.to_bytes(), SimTime).time == t

            sync(0.5, 0)
            assert not any(m.active for _, m in list(listener.directions.queue))
            received = svc.counters.snapshot().get("in", 0)
            listener.session.put(svc.keys.sim_events, codec.encode(EpisodeEvent(
                stamp=1.0, seq=1, sender="sim.t", episode_id="ep-1", kind="started",
                detail={"user": "script", "script": "1.0 left", "magnitude": 0.8})))
            wait_until(lambda: svc.counters.snapshot().get("in", 0) > received)  # the event in the service's inbox
            sync(1.0, 0)  # the episode starts: the press is made before the reply (stamped 1.0, below;
            # the reply may overtake the publication on its way here, so wait for it to arrive)
            wait_until(lambda: any(m.active for _, m in list(listener.directions.queue)))
            active = [m for _, m in list(listener.directions.queue) if m.active]
            assert active and active[0].direction == "left" and active[0].magnitude == 0.8
            assert active[0].stamp == 1.0  # stamped with sim time
            for k in range(1, 15):
                if k == 7:  # a wall-clock gap changes nothing (a pause between syncs, not a wait for anything)
                    time.sleep(0.05)
                sync(1.0 + k / 15, k)
            assert listener.directions.queue[-1][1].active  # 14/15 s in: still steering
            sync(2.0, 15)  # one second of sim time: released
            wait_until(lambda: not listener.directions.queue[-1][1].active)  # the release is on its way (a reply may overtake it)
            assert listener.directions.queue[-1][1].stamp == 2.0
        finally:
            listener.close()


def test_a_started_event_wakes_the_episode_user_at_the_sync_of_its_instant():
    """Lockstep start race: the user's thread already sleeps past the sync's time (it polled for a
    started event just before it arrived), yet the sync's reply comes only after its press is out,
    so an episode's first chunk is always decoded with its steering."""
    from tokensteer_proto.messages import EpisodeEvent, SimTime

    settings = _settings(unique_namespace(), "scripted", use_sim_time=True, sync_timeout_s=30.0, plugin_options={"scripted": {
        "on_episode": True, "mode": "script"}})
    with IntentService(settings) as svc:
        listener = Listener(svc)
        try:
            def sync(t: float) -> None:
                req = SimTime(stamp=t, seq=int(t * 100), sender="sim.t", time=t, step=0, episode_id="ep-2")
                replies = list(listener.session.get(svc.keys.clock_sync("intent"), payload=codec.encode(req), timeout=5.0))
                assert codec.decode(replies[0].ok.payload.to_bytes(), SimTime).time == t

            sync(3.0)  # the user polls for an episode: it now sleeps until 3.01
            wait_until(lambda: svc.plugins_settled(3.0))
            received = svc.counters.snapshot().get("in", 0)
            listener.session.put(svc.keys.sim_events, codec.encode(EpisodeEvent(
                stamp=3.0, seq=1, sender="sim.t", episode_id="ep-2", kind="started",
                detail={"user": "script", "script": "1.0 right"})))
            wait_until(lambda: svc.counters.snapshot().get("in", 0) > received)
            sync(3.0)  # the episode's first instant, before the user's sleep is over
            # Made at 3.0, so before the reply (a reply may overtake a publication on the way here;
            # without the wake the press would wait for a sim time after 3.01, which never comes).
            wait_until(lambda: any(m.active for _, m in list(listener.directions.queue)))
            active = [m for _, m in list(listener.directions.queue) if m.active]
            assert active and active[0].direction == "right" and active[0].stamp == 3.0
            assert svc.counters.snapshot().get("clock_sync_timeouts", 0) == 0
        finally:
            listener.close()
