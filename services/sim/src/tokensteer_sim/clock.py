"""The sim's clock: sim time advances one control period per executed step, and is published.

Sim time is `base + step / 15` with an integer `base` per episode (each episode starts on a whole
second, at least a control period after the time before it, so that whatever sleeps on the clock
wakes up to see the new episode), so a duration measured inside an episode is the same
whichever episodes came before it: a resumed experiment sees the same times as an uninterrupted one.

In lockstep mode the sim also waits, after every step, until each clock follower (intent, then
kinematics, in pipeline order) has done everything it does at the new time: the intent service's
plugins have acted and its intent is out, then the kinematics service has made the steering tokens
from the new state. The next observation therefore meets exactly the steering of its own instant,
however slow or fast the machine.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

from tokensteer_proto import robot
from tokensteer_proto.clock import SimClock
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import SimTime
from tokensteer_proto.runtime import QueryError

PERIOD = 1.0 / robot.CONTROL_HZ


class SimTimeSource:
    """Counts sim time and feeds the sim's own clock (when it runs on sim time)."""

    def __init__(self, clock: SimClock | None = None) -> None:
        self._clock = clock
        self.base = 0
        self.steps = 0
        """Control steps since the current episode started."""
        self.total_steps = 0

    @property
    def time(self) -> float:
        return self.base + self.steps * PERIOD

    def start_episode(self) -> float:
        """Jump to the next whole second (at least a control period later); returns the new time."""
        self.base = math.floor(self.time + PERIOD) + 1
        self.steps = 0
        self._feed()
        return self.time

    def step(self) -> float:
        """One control period later; returns the new time."""
        self.steps += 1
        self.total_steps += 1
        self._feed()
        return self.time

    def _feed(self) -> None:
        if self._clock is not None:
            self._clock.advance(self.time)


class LockstepSync:
    """Asks each follower, in order, to catch up with a sim time (`keys.clock_sync`)."""

    def __init__(self, keys: Keys, followers: Sequence[str], timeout_s: float,
                 query: Callable[..., SimTime], count: Callable[[str], None], warn: Callable[[str], None]) -> None:
        self.keys = keys
        self.followers = tuple(followers)
        self.timeout_s = timeout_s
        self._query = query
        self._count = count
        self._warn = warn

    def __call__(self, request: SimTime) -> None:
        """Return once every follower present has answered (or missed its deadline, counted)."""
        for name in self.followers:
            started = time.monotonic()
            try:
                self._query(self.keys.clock_sync(name), request, SimTime, timeout_s=self.timeout_s)
                self._count("clock_syncs")
            except QueryError as exc:
                if time.monotonic() - started >= self.timeout_s * 0.9:  # no follower answers at once
                    self._count("clock_sync_timeouts")
                    self._warn(f"{name} did not catch up with sim time {request.time:.3f} in {self.timeout_s} s: {exc}")
                else:
                    self._count("clock_sync_absent")
