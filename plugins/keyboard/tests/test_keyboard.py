"""Key parsing and hold tracking with a fake clock; the plugin on a real pty."""

from __future__ import annotations

import logging
import os
import termios
import threading

import pytest
from tokensteer_proto.testing import wait_until

from tokensteer_intent.plugin import PluginContext
from tokensteer_plugin_keyboard import KeyboardPlugin
from tokensteer_plugin_keyboard.keys import HoldTracker, KeyParser
from tokensteer_proto.keys import Keys


def test_parser_arrows_wasd_and_split_sequences():
    p = KeyParser()
    assert p.feed(b"\x1b[A\x1b[Bwasd") == ["forward", "back", "forward", "left", "back", "right"]
    assert p.feed(b"\x1b[") == []            # half an arrow ...
    assert p.feed(b"D") == ["left"]           # ... completed by the next read
    assert p.feed(b"\x1bOCrRfF ") == ["right", "up", "up", "down", "down", "release"]
    assert p.feed(b"x\x1b[1;5Cq") == []       # unknown keys and sequences are skipped
    assert p.feed(b"\x1b[15~s") == ["back"]


def test_hold_first_press_then_repeats_then_timeout():
    h = HoldTracker(first_hold_s=0.6, repeat_hold_s=0.15)
    assert [e.direction for e in h.key("left", 0.0)] == ["left"]
    assert h.poll(0.5) == []                  # waiting for the terminal's repeat delay
    h.key("left", 0.55)                       # auto-repeat starts
    h.key("left", 0.58)
    assert h.poll(0.70) == []
    assert [e.kind for e in h.poll(0.74)] == ["release"]   # repeats stopped = key-up
    assert h.held is None


def test_hold_switch_space_and_latch():
    h = HoldTracker()
    h.key("up", 0.0)
    assert h.key("down", 0.1)[0].direction == "down" and h.held == "down"
    assert h.key("release", 0.2)[0].kind == "release" and h.held is None
    latch = HoldTracker(latch=True)
    latch.key("forward", 0.0)
    assert latch.poll(100.0) == [] and latch.held == "forward"


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    yield master, os.ttyname(slave), slave
    for fd in (master, slave):
        try:
            os.close(fd)
        except OSError:
            pass


def test_plugin_on_a_pty_holds_releases_and_restores_the_terminal(pty_pair):
    master, path, slave = pty_pair
    before = termios.tcgetattr(slave)
    plugin = KeyboardPlugin({"input": path, "rate_hz": 50, "first_hold_s": 0.3, "repeat_hold_s": 0.1})
    plugin.start(PluginContext("keyboard", {}, Keys("t"), logging.getLogger("t")))
    during = termios.tcgetattr(slave)
    assert not during[3] & termios.ICANON and not during[3] & termios.ECHO  # cbreak while running
    got: list = []
    thread = threading.Thread(target=lambda: got.extend(plugin.samples()), daemon=True)
    thread.start()
    seen = lambda kind, direction=None: [s for s in list(got) if (s.kind, s.direction) == (kind, direction)]  # noqa: E731
    os.write(master, b"d")
    # the terminal's auto-repeat (a key every 40 ms) until the plugin has re-sent the held key 10 times
    wait_until(lambda: os.write(master, b"d") and len(seen("discrete", "right")) >= 10, interval_s=0.04)
    wait_until(lambda: seen("release"))     # repeats stop: released by its timeout
    os.write(master, b"\x1b[A")
    wait_until(lambda: seen("discrete", "forward"))
    os.write(master, b" ")                 # space releases at once
    wait_until(lambda: len(seen("release")) >= 2)
    plugin.close()
    thread.join(2)
    assert not thread.is_alive()
    kinds = [(s.kind, s.direction) for s in got]
    dedup = [k for i, k in enumerate(kinds) if i == 0 or k != kinds[i - 1]]
    assert dedup == [("discrete", "right"), ("release", None), ("discrete", "forward"), ("release", None)]
    assert kinds.count(("discrete", "right")) >= 10        # re-sent at 50 Hz while held
    assert termios.tcgetattr(slave) == before             # restored


def test_terminal_restored_after_an_error(pty_pair, monkeypatch):
    master, path, slave = pty_pair
    before = termios.tcgetattr(slave)
    plugin = KeyboardPlugin({"input": path})
    plugin.start(PluginContext("keyboard", {}, Keys("t"), logging.getLogger("t")))

    def broken(data):
        raise RuntimeError("parser bug")

    monkeypatch.setattr(plugin.parser, "feed", broken)
    os.write(master, b"w")
    with pytest.raises(RuntimeError, match="parser bug"):
        list(plugin.samples())
    assert termios.tcgetattr(slave) == before


def test_no_terminal_is_a_named_refusal():
    from tokensteer_intent.errors import PluginError

    with pytest.raises(PluginError, match="keyboard.*cannot open terminal"):
        KeyboardPlugin({"input": "/nonexistent/tty"}).start(
            PluginContext("keyboard", {}, Keys("t"), logging.getLogger("t")))
