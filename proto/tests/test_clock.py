"""The wall and sim clocks: sleeping on sim time, settling, ages."""

from __future__ import annotations

import threading
import time

import pytest

from tokensteer_proto.clock import SimClock, WallClock, make_clock
from tokensteer_proto.testing import wait_until


def test_sim_time_stands_still_until_advanced_and_never_goes_back():
    clock = SimClock()
    woke = threading.Event()

    def sleeper():
        clock.sleep(0.5)
        woke.set()

    thread = threading.Thread(target=sleeper, daemon=True)
    thread.start()
    wait_until(lambda: clock.sleeping_until(thread) == 0.5)  # asleep on sim time: wall time changes nothing
    assert not woke.is_set() and clock.now() == 0.0
    clock.advance(0.4)
    assert clock.wait_settled([thread], 0.4, 60.0) and not woke.is_set()  # still asleep, until 0.5
    clock.advance(0.5)
    assert woke.wait(2.0)
    clock.advance(0.1)
    assert clock.now() == 0.5 and clock.monotonic() == 0.5


def test_sim_sleep_returns_false_when_stopped():
    clock, stop = SimClock(), threading.Event()
    result = []
    thread = threading.Thread(target=lambda: result.append(clock.sleep(10.0, stop)), daemon=True)
    thread.start()
    wait_until(lambda: clock.sleeping_until(thread) == 10.0)  # asleep, for 10 s of sim time
    stop.set()
    thread.join(1.0)
    assert result == [False]


def test_settled_means_every_clock_user_sleeps_past_the_instant():
    clock = SimClock(1.0)
    go = threading.Event()

    def plugin():
        clock.sleep(0.05)  # a clock user from now on
        go.wait(5.0)  # busy (not sleeping on the clock) until released
        clock.sleep(0.5)

    other = threading.Thread(target=lambda: time.sleep(0.5), daemon=True)  # never uses the clock: ignored
    thread = threading.Thread(target=plugin, daemon=True)
    other.start()
    thread.start()
    assert clock.wait_settled([thread, other], 1.0, 2.0)  # asleep until 1.05
    clock.advance(1.05)
    assert not clock.wait_settled([thread], 1.05, 0.2)  # awake and busy
    go.set()
    assert clock.wait_settled([thread], 1.05, 2.0)  # asleep until 1.55
    assert not clock.settled([thread], 1.6)


def test_wake_ends_a_sleep_early_and_unsettles_the_thread_until_it_sleeps_again():
    clock, again = SimClock(2.0), threading.Event()
    returned = []

    def plugin():
        returned.append((clock.sleep(5.0), clock.now()))  # would wake at 7.0
        again.wait(5.0)
        clock.sleep(5.0)

    thread = threading.Thread(target=plugin, daemon=True)
    assert not clock.wake(thread)  # not started, not sleeping: nothing to do
    thread.start()
    assert clock.wait_settled([thread], 2.0, 2.0)
    assert clock.wake(thread)
    assert not clock.settled([thread], 2.0)  # woken: it may still act at 2.0
    wait_until(lambda: returned)
    assert returned == [(True, 2.0)]  # returned at once, time unchanged
    assert not clock.settled([thread], 2.0)
    again.set()
    assert clock.wait_settled([thread], 2.0, 2.0)  # asleep again, until 7.0


def test_ages_follow_the_clock():
    sim = SimClock(10.0)
    assert sim.age(stamp=9.5, received=0.0) == pytest.approx(0.5)  # from the stamp: arrival is no measure
    wall = WallClock()
    assert 0.0 <= wall.age(stamp=0.0, received=time.monotonic()) < 0.1  # from arrival: senders' clocks differ
    assert isinstance(make_clock(True), SimClock) and isinstance(make_clock(False), WallClock)
