"""The scripted intent plugin: a timed script, or an oracle that plays the user in experiments."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from tokensteer_intent.errors import PluginError
from tokensteer_intent.plugin import IntentInput, PluginContext
from tokensteer_proto.messages import EpisodeEvent, RobotState

from .oracle import OracleSettings, OracleUser
from .script import at, read


def _flag(value: Any) -> bool:
    return value if isinstance(value, bool) else str(value).strip().lower() in ("1", "true", "yes", "on")


def _points(text: str) -> list[np.ndarray]:
    """`"x,y,z; x,y,z"` -> positions (m, robot base frame)."""
    out = []
    for chunk in str(text).split(";"):
        if chunk.strip():
            xyz = [float(v) for v in chunk.split(",")]
            if len(xyz) != 3 or not np.all(np.isfinite(xyz)):
                raise ValueError(f"target {chunk.strip()!r} must be x,y,z")
            out.append(np.array(xyz))
    return out


def event_goal(event: EpisodeEvent | None) -> np.ndarray | None:
    """A goal carried by an episode event: detail keys `target_x`, `target_y`, `target_z` (m)."""
    if event is None:
        return None
    try:
        xyz = [float(event.detail[f"target_{a}"]) for a in "xyz"]
    except (KeyError, TypeError, ValueError):
        return None
    return np.array(xyz)


class ScriptedPlugin:
    """Plays a timed direction script, or (mode=oracle) a simulated user steering to a target.

    Options (script mode):
        script      path to a script file, or the steps inline ("1 rest, 2 left, 0.5 up")
        loop        repeat the script (default false)
        on_episode  start the script when the sim starts an episode (its `started` event) and play
                    it once per episode, instead of at once (default false) — the paper's
                    protocol: steer toward the target for the first second of the episode
    Options (mode=oracle): reads `RobotState.ee_position` from the sim over Zenoh and presses
    keys toward the current goal:
        targets     "x,y,z[; x,y,z ...]" subgoals in order (m, base frame); without it the goal is
                    taken from the latest sim episode event with detail target_x/target_y/target_z
        tolerance_m, burst_s, min_burst_s, expected_speed, reaction_s, reaction_jitter,
                    error_rate, seed, axes (comma list): see `oracle.OracleSettings`
        max_state_age_s  robot state older than this is not acted on (default 1.0)
    Both: rate_hz (default 20) is the re-send rate of a held key.
    """

    SELFTEST_OPTIONS = {"script": "0.2 left, 0.1 rest, 0.2 up"}

    def __init__(self, options: Mapping[str, Any]) -> None:
        self.options = dict(options)
        self.mode = str(options.get("mode", "script"))
        if self.mode not in ("script", "oracle"):
            raise ValueError(f"mode {self.mode!r}: use script or oracle")
        self.rate_hz = float(options.get("rate_hz", 20.0))
        self.loop = _flag(options.get("loop", False))
        self.on_episode = _flag(options.get("on_episode", False))
        self._closed = threading.Event()
        self.steps = read(str(options["script"])) if self.mode == "script" and "script" in options else None
        self.goals = _points(options["targets"]) if "targets" in options else []
        names = ("tolerance_m", "burst_s", "min_burst_s", "expected_speed", "reaction_s", "reaction_jitter", "error_rate")
        o = {k: options[k] for k in names if k in options}
        axes = tuple(a.strip() for a in str(options["axes"]).split(",")) if "axes" in options else None
        self.oracle = OracleSettings(**{k: float(v) for k, v in o.items()}, **({"axes": axes} if axes else {}))
        self.user = OracleUser(self.oracle, int(options.get("seed", 0)))
        self.max_state_age_s = float(options.get("max_state_age_s", 1.0))

    def start(self, context: PluginContext) -> None:
        self.context = context
        if self.mode == "script":
            if self.steps is None:
                raise PluginError(context.name, "script mode needs the option `script` (a file or inline steps)")
            self.events = context.subscribe(context.keys.sim_events, EpisodeEvent) if self.on_episode else None
            return
        self.robot = context.subscribe(context.keys.robot_state, RobotState)
        self.events = context.subscribe(context.keys.sim_events, EpisodeEvent) if not self.goals else None

    def samples(self) -> Iterator[IntentInput]:
        yield from (self._script() if self.mode == "script" else self._oracle())

    def _sleep(self, s: float) -> bool:
        return not self._closed.wait(max(0.0, s))

    def _hold(self, direction: str, duration: float, confidence: float = 1.0) -> Iterator[IntentInput]:
        end = time.time() + duration
        period = 1.0 / self.rate_hz
        while not self._closed.is_set():
            now = time.time()
            if now >= end:
                return
            yield IntentInput.discrete(direction, confidence, now)
            self._sleep(min(period, end - time.time()))

    def _next_episode(self, played: str | None) -> str | None:
        """Wait for a `started` event of an episode not played yet; its id (None once closed)."""
        while not self._closed.is_set():
            event = self.events.get()
            if event is not None and event.kind == "started" and event.episode_id != played:
                return event.episode_id
            self._sleep(0.01)
        return None

    def _script(self) -> Iterator[IntentInput]:
        played: str | None = None
        while not self._closed.is_set():
            if self.on_episode:
                played = self._next_episode(played)
                if played is None:
                    return
            t0, last = time.time(), None
            while not self._closed.is_set():
                cur = at(self.steps, time.time() - t0)
                if cur is None:
                    break
                i, step = cur
                if i != last and step.direction is None:
                    yield IntentInput.release()
                last = i
                if step.direction is None:
                    self._sleep(min(0.05, sum(s.duration_s for s in self.steps[: i + 1]) - (time.time() - t0)))
                else:
                    yield IntentInput.discrete(step.direction, step.confidence)
                    self._sleep(1.0 / self.rate_hz)
            if not self._closed.is_set() and not self.loop:
                yield IntentInput.release()
            if not (self.loop or self.on_episode):
                break

    def _goal(self) -> np.ndarray | None:
        if self.goals:
            return self.goals[0]
        return event_goal(self.events.get()) if self.events is not None else None

    def _oracle(self) -> Iterator[IntentInput]:
        while not self._closed.is_set():
            state = self.robot.get()
            goal = self._goal()
            if state is None or goal is None or self.robot.age() > self.max_state_age_s:
                self._sleep(0.05)
                continue
            key = self.user.choose(state.ee_position, goal)
            if key is None:
                if len(self.goals) > 1:
                    self.goals.pop(0)  # subgoal reached: on to the next
                    continue
                self._sleep(0.1)
                continue
            yield from self._hold(key, self.user.burst(state.ee_position, goal, key))
            if self._closed.is_set():
                return
            yield IntentInput.release()
            self._sleep(self.user.reaction())

    def close(self) -> None:
        self._closed.set()
