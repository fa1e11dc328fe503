"""Terminal bytes -> key names, and held-key tracking. Pure logic (fake clock friendly).

A terminal sends no key-up events. A key counts as held while presses keep arriving: after the
first press, until the terminal's auto-repeat delay has had time to start (`first_hold_s`); after a
repeat, for `repeat_hold_s`. Then it is released, exactly as if a key-up had been seen.
"""

from __future__ import annotations

from dataclasses import dataclass

KEYMAP: dict[bytes, str] = {
    b"\x1b[A": "forward", b"\x1bOA": "forward", b"w": "forward", b"W": "forward",
    b"\x1b[B": "back", b"\x1bOB": "back", b"s": "back", b"S": "back",
    b"\x1b[D": "left", b"\x1bOD": "left", b"a": "left", b"A": "left",
    b"\x1b[C": "right", b"\x1bOC": "right", b"d": "right", b"D": "right",
    b"r": "up", b"R": "up",
    b"f": "down", b"F": "down",
    b" ": "release",
}
"""Arrows and WASD: forward/back/left/right (robot base frame, seen from behind the robot);
R/F: up/down; space: release."""

HELP = "tokensteer keyboard: arrows/WASD move, R up, F down, space release, Ctrl-C quit"


class KeyParser:
    """Splits a byte stream into key names; unknown bytes and sequences are skipped."""

    def __init__(self) -> None:
        self._buf = b""

    def feed(self, data: bytes) -> list[str]:
        self._buf += data
        keys: list[str] = []
        while self._buf:
            if self._buf[:1] == b"\x1b":
                if len(self._buf) < 3:
                    break  # maybe the rest of an escape sequence is still on its way
                seq = self._buf[:3]
                if seq in KEYMAP:
                    keys.append(KEYMAP[seq])
                    self._buf = self._buf[3:]
                    continue
                # some other escape sequence: skip to its final byte (a letter or ~)
                end = next((i for i in range(1, len(self._buf)) if chr(self._buf[i]).isalpha() or self._buf[i:i + 1] == b"~"), None)
                if end is None:
                    break
                self._buf = self._buf[end + 1:]
                continue
            ch, self._buf = self._buf[:1], self._buf[1:]
            if ch in KEYMAP:
                keys.append(KEYMAP[ch])
        return keys

    def flush(self) -> None:
        """Drop a dangling partial sequence (e.g. a lone ESC press)."""
        self._buf = b""


@dataclass
class Event:
    kind: str
    """`press` (a direction is held, re-sent at the emit rate) or `release`."""
    direction: str | None = None


class HoldTracker:
    """Turns key presses (with their times) into held directions and releases."""

    def __init__(self, first_hold_s: float = 0.6, repeat_hold_s: float = 0.15, latch: bool = False) -> None:
        self.first_hold_s, self.repeat_hold_s, self.latch = first_hold_s, repeat_hold_s, latch
        self.held: str | None = None
        self._deadline = 0.0
        self._repeats = 0

    def key(self, name: str, now: float) -> list[Event]:
        if name == "release":
            self.held = None
            return [Event("release")]
        if name == self.held:
            self._repeats += 1
        else:
            self.held, self._repeats = name, 0
        self._deadline = now + (self.first_hold_s if self._repeats == 0 else self.repeat_hold_s)
        return [Event("press", name)]

    def poll(self, now: float) -> list[Event]:
        """Release a key whose presses stopped arriving (no-op when latching)."""
        if self.held is not None and not self.latch and now >= self._deadline:
            self.held = None
            return [Event("release")]
        return []

    def next_deadline(self) -> float | None:
        return None if self.held is None or self.latch else self._deadline
