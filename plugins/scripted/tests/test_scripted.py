"""Scripts, and the oracle user closing the loop on a fake robot."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from tokensteer_intent.plugin import PluginContext
from tokensteer_plugin_scripted import ScriptedPlugin
from tokensteer_plugin_scripted.oracle import OracleSettings, OracleUser, oracle_for
from tokensteer_plugin_scripted.plugin import event_goal
from tokensteer_plugin_scripted.script import at, parse, read
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import EpisodeEvent, RobotState
from tokensteer_proto.testing import wait_until


def test_parse_file_and_inline(tmp_path):
    path = tmp_path / "s.txt"
    path.write_text("# demo\n1.0 rest\n2.5 left   # hold\n0.5 up:0.8\n")
    steps = read(str(path))
    assert [(s.duration_s, s.direction, s.confidence) for s in steps] == [(1.0, None, 1.0), (2.5, "left", 1.0), (0.5, "up", 0.8)]
    assert read("1 rest, 2.5 left, 0.5 up:0.8") == steps
    assert at(steps, 0.5)[0] == 0 and at(steps, 3.4)[0] == 1 and at(steps, 3.6)[0] == 2 and at(steps, 4.1) is None


@pytest.mark.parametrize("text, match", [("2 north", "unknown direction"), ("x left", "not a number"), ("", "no steps"), ("1 up:2", "confidence")])
def test_bad_scripts_are_named(text, match):
    with pytest.raises(ValueError, match=match):
        parse(text)


def _ctx(subscriber=None) -> PluginContext:
    return PluginContext("scripted", {}, Keys("t"), logging.getLogger("t"), subscriber=subscriber)


def test_script_timing():
    """On a sim clock the test drives (10 ms a tick), so a loaded machine changes nothing."""
    from tokensteer_proto.clock import SimClock

    clock = SimClock()
    plugin = ScriptedPlugin({"script": "0.2 left, 0.2 rest, 0.2 down", "rate_hz": 50})
    plugin.start(PluginContext("scripted", {}, Keys("t"), logging.getLogger("t"), clock=clock))
    got: list = []
    thread = threading.Thread(target=lambda: got.extend((s.kind, s.direction, s.source_stamp) for s in plugin.samples()), daemon=True)
    thread.start()
    for tick in range(1, 200):
        assert clock.wait_settled([thread], clock.now(), 30.0)
        if not thread.is_alive():
            break
        clock.advance(tick / 100)
    thread.join(5.0)
    seq = [(k, d) for i, (k, d, _) in enumerate(got) if i == 0 or (k, d) != got[i - 1][:2]]
    assert seq == [("discrete", "left"), ("release", None), ("discrete", "down"), ("release", None)]
    first_down = next(t for k, d, t in got if d == "down")
    assert first_down == pytest.approx(0.4, abs=0.011)
    assert got[-1][2] == pytest.approx(0.6, abs=0.03)


def test_oracle_choice_and_errors():
    user = OracleUser(OracleSettings(error_rate=0.0))
    assert user.choose(np.zeros(3), np.array([0.0, -0.2, 0.05])) == "right"
    assert user.choose(np.zeros(3), np.array([0.02, 0.0, 0.0])) is None
    noisy = OracleUser(OracleSettings(error_rate=0.5), seed=1)
    picks = [noisy.choose(np.zeros(3), np.array([0.5, 0, 0])) for _ in range(400)]
    assert 0.4 < np.mean([p != "forward" for p in picks]) < 0.6


class FakeRobot:
    """A point end-effector moving at 0.5 m/s along the key the oracle holds."""

    def __init__(self) -> None:
        self.ee = np.array([0.5, 0.0, 0.3])
        self.t = time.monotonic()

    def move(self, direction: str | None) -> None:
        from tokensteer_plugin_scripted.oracle import AXES

        now = time.monotonic()
        if direction is not None:
            self.ee = self.ee + AXES[direction] * 0.5 * (now - self.t)
        self.t = now

    def get(self) -> RobotState:
        return RobotState(stamp=time.time(), seq=1, sender="sim", joint_position=np.zeros(7), joint_velocity=np.zeros(7),
                          gripper_position=0.0, ee_position=self.ee, ee_quat=np.array([1.0, 0, 0, 0]))

    def age(self) -> float:
        return 0.0


def test_an_episode_brings_its_own_user():
    """One simulated person per episode: the episode's detail sets that user's reaction time,
    error rate, burst and speed over the plugin's defaults; a bad value is refused, named."""
    base = OracleSettings(reaction_s=0.4, error_rate=0.05)
    user = oracle_for(base, {"user": "oracle", "reaction_s": 0.7, "error_rate": 0.12, "burst_s": 0.3,
                             "expected_speed": 0.6, "magnitude": 0.5})
    assert (user.reaction_s, user.error_rate, user.burst_s, user.expected_speed) == (0.7, 0.12, 0.3, 0.6)
    assert user.tolerance_m == base.tolerance_m and oracle_for(base, {"user": "oracle"}) is base
    with pytest.raises(ValueError, match="error_rate"):
        oracle_for(base, {"error_rate": 1.5})
    slow, quick = OracleUser(user, seed=1), OracleUser(base, seed=1)
    assert 0.7 * 0.75 <= slow.reaction() <= 0.7 * 1.25 and quick.reaction() < 0.4 * 1.25


def test_oracle_reaches_subgoals_in_closed_loop():
    robot = FakeRobot()
    plugin = ScriptedPlugin({"mode": "oracle", "targets": "0.6,0.1,0.3; 0.6,0.1,0.2", "burst_s": 0.1,
                             "reaction_s": 0.05, "error_rate": 0.1, "tolerance_m": 0.02, "rate_hz": 100})
    plugin.start(_ctx(lambda key, model, wakes: robot))
    held = None
    pressed = set()
    deadline = time.time() + 5.0
    for s in plugin.samples():
        robot.move(held)
        held = s.direction if s.kind == "discrete" else None
        pressed.add(s.direction)
        if np.allclose(robot.ee, [0.6, 0.1, 0.2], atol=0.04) and len(plugin.goals) == 1 or time.time() > deadline:
            plugin.close()
    assert np.allclose(robot.ee, [0.6, 0.1, 0.2], atol=0.04), robot.ee
    assert {"forward", "left", "down"} <= pressed


def test_oracle_goal_from_episode_event():
    ev = EpisodeEvent(stamp=1.0, seq=1, sender="sim", episode_id="e1", kind="started",
                      detail={"target_x": 0.4, "target_y": -0.1, "target_z": 0.05})
    assert event_goal(ev).tolist() == [0.4, -0.1, 0.05]
    assert event_goal(EpisodeEvent(stamp=1.0, seq=1, sender="sim", episode_id="e1", kind="started")) is None


def test_oracle_waits_without_robot_state_and_closes_fast():
    class Nothing:
        looks = 0

        def get(self):
            self.looks += 1
            return None

        def age(self):
            return float("inf")

    state = Nothing()
    plugin = ScriptedPlugin({"mode": "oracle", "targets": "0,0,0"})
    plugin.start(_ctx(lambda key, model, wakes: state))
    got = []
    thread = threading.Thread(target=lambda: got.extend(plugin.samples()), daemon=True)
    thread.start()
    wait_until(lambda: state.looks >= 3)  # it has looked at the (absent) state three times
    plugin.close()
    thread.join(1.0)
    assert not thread.is_alive() and got == []


def test_script_on_episode_plays_once_per_started_episode():
    class Events:
        def __init__(self) -> None:
            self.event: EpisodeEvent | None = None

        def start(self, episode_id: str) -> None:
            self.event = EpisodeEvent(stamp=time.time(), seq=1, sender="sim", episode_id=episode_id, kind="started")

        def get(self):
            self.looks += 1
            return self.event

        def age(self):
            return 0.0

    events = Events()
    events.looks = 0
    plugin = ScriptedPlugin({"script": "0.1 left", "on_episode": True, "rate_hz": 50})
    plugin.start(_ctx(lambda key, model, wakes: events))
    got: list = []
    thread = threading.Thread(target=lambda: got.extend((s.kind, time.time()) for s in plugin.samples()), daemon=True)
    thread.start()
    wait_until(lambda: events.looks >= 3)
    assert got == []  # nothing before an episode starts (it has looked for one three times)
    t_start = time.time()
    events.start("ep-1")
    wait_until(lambda: got and got[-1][0] == "release")  # the 0.1 s script played out
    first = [k for k, _ in got]
    assert first[0] == "discrete" and first[-1] == "release" and got[0][1] - t_start < 1.0
    events.start("ep-1")  # the same episode again: not replayed
    looked = events.looks
    wait_until(lambda: events.looks >= looked + 3)
    assert len(got) == len(first)
    events.start("ep-2")
    wait_until(lambda: len(got) > len(first) and got[-1][0] == "release")
    plugin.close()
    thread.join(5.0)
    assert [k for k, _ in got[len(first):]][-1] == "release" and len(got) > len(first)
