"""Time for every service: the wall clock, or the simulation's clock (ROS 2's `use_sim_time`).

The sim publishes its time on `keys.clock` (`SimTime`). A service started with
`TOKENSTEER_USE_SIM_TIME=true` reads every time it acts on from there — message stamps, token
expiry, freshness checks, dwell and release timers, a plugin's "steer for the first second" — and
the wall clock otherwise. Sim time stands still while the sim waits (for the policy in lockstep
mode), so an episode means the same thing at 15 Hz wall clock and as fast as the CPU allows.

Code that acts on time takes a `Clock` and never calls `time.time()` itself.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from typing import Protocol, runtime_checkable

_STOP_POLL_S = 0.05
"""A sim-clock sleeper re-checks its stop event this often (wall seconds): close() is never blocked."""


@runtime_checkable
class Clock(Protocol):
    """Where a service gets the time."""

    def now(self) -> float:
        """Seconds: the wall clock's epoch time, or sim time. Used for stamps and expiry."""
        ...

    def monotonic(self) -> float:
        """Seconds that never go back, for timeouts (sim time is monotonic already)."""
        ...

    def age(self, stamp: float, received: float) -> float:
        """How old a message is that was stamped `stamp` and arrived at `received` (`monotonic()`)."""
        ...

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        """Block for `seconds` of this clock's time; False if `stop` was set first."""
        ...


class WallClock:
    """The machine's clock."""

    def now(self) -> float:
        return time.time()

    def monotonic(self) -> float:
        return time.monotonic()

    def age(self, stamp: float, received: float) -> float:
        return time.monotonic() - received  # the sender's clock may differ from ours: count from arrival

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        if stop is None:
            time.sleep(max(0.0, seconds))
            return True
        return not stop.wait(max(0.0, seconds))


class SimClock:
    """Time as the sim says it is: it stands still until `advance()` moves it forward.

    It also knows which threads sleep on it and until when, so a service can tell when every
    clock-driven thread (an intent plugin) has finished with the current instant (`settled`).
    """

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._cond = threading.Condition()
        self._waiting: dict[int, float] = {}
        """Thread ident -> the time it sleeps until."""
        self._users: set[int] = set()
        """Threads that have slept on this clock at least once (the clock-driven ones)."""
        self._woken: set[int] = set()
        """Sleeping threads told to return early (`wake`)."""

    def now(self) -> float:
        return self._t

    def monotonic(self) -> float:
        return self._t

    def age(self, stamp: float, received: float) -> float:
        # every party stamps with the same sim time; arrival is no measure, since a message may
        # arrive just before the sim time it was made at reaches us
        return self._t - stamp

    def advance(self, t: float) -> None:
        """Move time forward to `t` (an older or equal time changes nothing) and wake sleepers."""
        with self._cond:
            if t > self._t:
                self._t = float(t)
                self._cond.notify_all()

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        ident = threading.get_ident()
        with self._cond:
            deadline = self._t + max(0.0, seconds)
            self._users.add(ident)
            self._waiting[ident] = deadline
            self._cond.notify_all()  # a waiter in `wait_settled` re-checks
            try:
                while self._t < deadline and ident not in self._woken:
                    if stop is not None and stop.is_set():
                        return False
                    self._cond.wait(_STOP_POLL_S)
            finally:
                self._waiting.pop(ident, None)
                self._woken.discard(ident)
        return not (stop is not None and stop.is_set())

    def wake(self, thread: threading.Thread) -> bool:
        """End `thread`'s sleep now, before its time (it returns as if its time had come), so it
        acts at the current instant; until it sleeps again it is not `settled`. False (nothing
        done) when it is not sleeping on this clock."""
        with self._cond:
            if thread.ident not in self._waiting:
                return False
            del self._waiting[thread.ident]
            self._woken.add(thread.ident)
            self._cond.notify_all()
            return True

    def sleeping_until(self, thread: threading.Thread) -> float | None:
        """The sim time `thread` sleeps until on this clock; None when it is not sleeping on it."""
        with self._cond:
            return self._waiting.get(thread.ident) if thread.ident is not None else None

    def settled(self, threads: Iterable[threading.Thread], t: float) -> bool:
        """True when every live thread of `threads` that sleeps on this clock sleeps past `t`:
        none of them will do anything more at time `t`. Threads that never used it do not count."""
        with self._cond:
            return self._settled(threads, t)

    def wait_settled(self, threads: Iterable[threading.Thread], t: float, timeout_s: float) -> bool:
        """Block (at most `timeout_s` wall seconds) until `settled(threads, t)`."""
        threads = list(threads)
        end = time.monotonic() + timeout_s
        with self._cond:
            while not self._settled(threads, t):
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, _STOP_POLL_S))
            return True

    def _settled(self, threads: Iterable[threading.Thread], t: float) -> bool:
        for thread in threads:
            ident = thread.ident
            if ident is None or ident not in self._users or not thread.is_alive():
                continue
            if self._waiting.get(ident, float("-inf")) <= t:
                return False
        return True


def make_clock(use_sim_time: bool) -> WallClock | SimClock:
    """The clock a service runs on: sim time when told to, else the wall clock."""
    return SimClock() if use_sim_time else WallClock()
