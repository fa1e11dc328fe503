"""The scripted intent plugin: a timed script, or an oracle that plays the user in experiments."""

from __future__ import annotations

import threading
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from tokensteer_intent.errors import PluginError
from tokensteer_intent.plugin import IntentInput, PluginContext
from tokensteer_proto.clock import Clock, WallClock
from tokensteer_proto.messages import EpisodeEvent, RobotState, UserGoal

from .oracle import EPISODE_FIELDS, OracleSettings, OracleUser, oracle_for
from .script import Step, at, read

END_KINDS = ("success", "timeout", "stopped", "error")
"""Episode events after which an episode's user stops."""
USER_MODES = ("script", "oracle", "none")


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


def _magnitude(value: Any) -> float | None:
    if value is None:
        return None
    m = float(value)
    if not 0.0 < m <= 2.0:
        raise ValueError(f"magnitude {m} m/s must be in (0, 2]")
    return m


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
    """Plays a timed direction script, or (mode=oracle) a simulated user steering to a goal.

    Options (script mode):
        script      path to a script file, or the steps inline ("1 rest, 2 left, 0.5 up")
        loop        repeat the script (default false)
    Options (mode=oracle): reads `RobotState.ee_position` from the sim over Zenoh and presses
    keys toward the current goal:
        targets     "x,y,z[; x,y,z ...]" subgoals in order (m, base frame); without it the goal is
                    the sim's `UserGoal` hint for the episode (the task's idea of where a person
                    would steer now; None: let the policy act), else the latest sim episode event's
                    detail target_x/target_y/target_z
        tolerance_m, burst_s, min_burst_s, expected_speed, reaction_s, reaction_jitter,
                    error_rate, seed, axes (comma list): see `oracle.OracleSettings`
        max_state_age_s  robot state older than this is not acted on (default 1.0)
    Both:
        on_episode  act once per sim episode, from its `started` event to its end — the paper's
                    protocol (e.g. steer toward the target for the first second of the episode).
                    The episode's start command may choose for that episode (`EpisodeCommand.detail`,
                    copied into the started event): `user` (script, oracle or none), `script`
                    (inline steps), `magnitude` (m/s), and the oracle's own settings
                    (`oracle.EPISODE_FIELDS`: reaction_s, error_rate, burst_s, expected_speed, ...;
                    one simulated person per episode); the oracle's randomness is then seeded with
                    `seed` + the episode's seed, so an episode replays exactly
        magnitude   speed (m/s) of every press (default: the intent service's filter magnitude)
        rate_hz     re-send rate of a held key (default 20)
    All timing is on the service's clock (`PluginContext.clock`): sim time in a lockstep run.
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
        self.magnitude = _magnitude(options.get("magnitude"))
        self._episode_magnitude = self.magnitude
        self._closed = threading.Event()
        self.steps = read(str(options["script"])) if "script" in options else None
        self.targets = _points(options["targets"]) if "targets" in options else []
        self.goals = list(self.targets)
        o = {k: options[k] for k in EPISODE_FIELDS if k in options}
        axes = tuple(a.strip() for a in str(options["axes"]).split(",")) if "axes" in options else None
        self.oracle = OracleSettings(**{k: float(v) for k, v in o.items()}, **({"axes": axes} if axes else {}))
        self.seed = int(options.get("seed", 0))
        self.user = OracleUser(self.oracle, self.seed)
        self.max_state_age_s = float(options.get("max_state_age_s", 1.0))
        self.clock: Clock = WallClock()
        self.events = self.robot = self.hints = None

    def start(self, context: PluginContext) -> None:
        self.context = context
        self.clock = getattr(context, "clock", None) or WallClock()
        if self.mode == "script" and self.steps is None and not self.on_episode:
            raise PluginError(context.name, "script mode needs the option `script` (a file or inline steps)")
        if self.on_episode or (self.mode == "oracle" and not self.targets):
            self.events = context.subscribe(context.keys.sim_events, EpisodeEvent, wakes=True)  # start on time in lockstep
        if self.mode == "oracle" or self.on_episode:
            self.robot = context.subscribe(context.keys.robot_state, RobotState)
            if not self.targets:
                self.hints = context.subscribe(context.keys.user_goal, UserGoal)

    def samples(self) -> Iterator[IntentInput]:
        if self.on_episode:
            yield from self._episodes()
        elif self.mode == "script":
            while not self._closed.is_set():
                yield from self._play(self.steps)
                if not self.loop:
                    if not self._closed.is_set():
                        yield IntentInput.release(self.clock.now())
                    return
        else:
            yield from self._oracle(None)

    def close(self) -> None:
        self._closed.set()

    # ----- time ---------------------------------------------------------------------------
    def _sleep(self, s: float) -> bool:
        return self.clock.sleep(s, self._closed)

    # ----- episodes -----------------------------------------------------------------------
    def _running(self, episode: str | None) -> bool:
        """Is `episode` still going (as far as the newest sim event says)?"""
        if episode is None or self.events is None:
            return True
        event = self.events.get()
        return event is None or (event.episode_id == episode and event.kind not in END_KINDS)

    def _next_started(self, played: str | None) -> EpisodeEvent | None:
        """Wait for a `started` event of an episode not played yet (None once closed)."""
        while not self._closed.is_set():
            event = self.events.get()
            if event is not None and event.kind == "started" and event.episode_id != played:
                return event
            self._sleep(0.01)
        return None

    def _episodes(self) -> Iterator[IntentInput]:
        played: str | None = None
        while not self._closed.is_set():
            event = self._next_started(played)
            if event is None:
                return
            played = event.episode_id
            try:
                mode, steps, magnitude = self._plan(event)
                oracle = oracle_for(self.oracle, event.detail)
            except ValueError as exc:
                self.context.log.warning("episode user refused", extra={"episode": played, "reason": str(exc)[:200]})
                continue
            self._episode_magnitude = magnitude
            if mode == "script":
                yield from self._play(steps, played)
            elif mode == "oracle":
                self.user = OracleUser(oracle, self.seed + (event.seed or 0))
                self.goals = list(self.targets)
                yield from self._oracle(played)
            if mode != "none" and not self._closed.is_set():
                yield IntentInput.release(self.clock.now())

    def _plan(self, event: EpisodeEvent) -> tuple[str, list[Step] | None, float | None]:
        """What to do in this episode: the started event's `user`, `script`, `magnitude`, else the options'."""
        d = event.detail
        mode = str(d.get("user", self.mode))
        if mode not in USER_MODES:
            raise ValueError(f"user {mode!r}: use one of {USER_MODES}")
        steps = read(str(d["script"])) if "script" in d else self.steps
        if mode == "script" and steps is None:
            raise ValueError("script mode needs a script (the option, or the episode's `script`)")
        magnitude = _magnitude(d["magnitude"]) if "magnitude" in d else self.magnitude
        return mode, steps, magnitude

    def _press(self, direction: str, confidence: float = 1.0) -> IntentInput:
        return IntentInput.discrete(direction, confidence, self.clock.now(), self._episode_magnitude)

    # ----- script -------------------------------------------------------------------------
    def _play(self, steps: list[Step], episode: str | None = None) -> Iterator[IntentInput]:
        """The script once, from now (stops early if `episode` ends)."""
        t0, last = self.clock.now(), None
        while not self._closed.is_set() and self._running(episode):
            cur = at(steps, self.clock.now() - t0)
            if cur is None:
                return
            i, step = cur
            if i != last and step.direction is None:
                yield IntentInput.release(self.clock.now())
            last = i
            if step.direction is None:
                self._sleep(min(0.05, sum(s.duration_s for s in steps[: i + 1]) - (self.clock.now() - t0)))
            else:
                yield self._press(step.direction, step.confidence)
                self._sleep(1.0 / self.rate_hz)

    # ----- oracle -------------------------------------------------------------------------
    def _goal(self, episode: str | None) -> np.ndarray | None:
        if self.goals:
            return self.goals[0]
        hint = self.hints.get() if self.hints is not None else None
        if hint is not None and (episode is None or hint.episode_id == episode):
            return hint.goal
        return event_goal(self.events.get()) if self.events is not None else None

    def _hold(self, direction: str, duration: float, episode: str | None) -> Iterator[IntentInput]:
        end = self.clock.now() + duration
        period = 1.0 / self.rate_hz
        while not self._closed.is_set() and self._running(episode):
            if self.clock.now() >= end:
                return
            yield self._press(direction)
            self._sleep(min(period, end - self.clock.now()))

    def _oracle(self, episode: str | None) -> Iterator[IntentInput]:
        while not self._closed.is_set() and self._running(episode):
            state = self.robot.get()
            goal = self._goal(episode)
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
            yield from self._hold(key, self.user.burst(state.ee_position, goal, key), episode)
            if self._closed.is_set():
                return
            yield IntentInput.release(self.clock.now())
            self._sleep(self.user.reaction())
