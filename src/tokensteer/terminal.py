"""The steering terminal: cbreak mode restored on every exit, session keys split from steering
keys, and a one-line status that other output scrolls above."""

from __future__ import annotations

import atexit
import os
import sys
import termios
import tty
from collections.abc import Callable
from typing import TextIO

SESSION_KEYS = {b"q": "quit", b"Q": "quit", b"n": "next", b"N": "next", b"t": "toggle", b"T": "toggle"}
"""Keys the session handles itself; every other byte goes on to the keyboard plugin."""


class Terminal:
    """This process's terminal in cbreak mode (Ctrl-C still interrupts), restored by `close()`,
    at interpreter exit, and by a context manager. Works on a plain stdin too (no tty: no mode)."""

    def __init__(self, stdin: TextIO = sys.stdin, stdout: TextIO = sys.stdout) -> None:
        self.fd = stdin.fileno()
        self.out = stdout
        self._saved = None
        self._status = ""
        if os.isatty(self.fd):
            self._saved = termios.tcgetattr(self.fd)
            atexit.register(self.close)
            tty.setcbreak(self.fd)

    def read(self) -> bytes:
        """What is waiting on stdin (call after select said it is readable); b"" at end of input."""
        return os.read(self.fd, 256)

    def status(self, line: str) -> None:
        """Redraw the status line in place."""
        self._status = line
        self.out.write("\r\x1b[K" + line)
        self.out.flush()

    def say(self, line: str) -> None:
        """Print a line above the status line."""
        self.out.write("\r\x1b[K" + line + "\n" + self._status)
        self.out.flush()

    def close(self) -> None:
        if self._saved is not None:
            try:
                termios.tcsetattr(self.fd, termios.TCSANOW, self._saved)
            except termios.error:
                pass
            self._saved = None
        self.out.write("\r\x1b[K")
        self.out.flush()

    def __enter__(self) -> "Terminal":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def split_keys(data: bytes, forward: Callable[[bytes], None]) -> list[str]:
    """Session commands in `data` (q, n, t), in order; everything else is passed to `forward`.
    Escape sequences (arrows: ESC [ A..D) go on whole, so their letters are never commands."""
    commands: list[str] = []
    rest = b""
    i = 0
    while i < len(data):
        if data[i:i + 1] == b"\x1b":
            end = i + 1
            while end < len(data) and data[end:end + 1] != b"\x1b" and not (end > i + 1 and chr(data[end]).isalpha()):
                end += 1
            rest += data[i:end + 1]
            i = end + 1
            continue
        ch = data[i:i + 1]
        if ch in SESSION_KEYS:
            if rest:
                forward(rest)
                rest = b""
            commands.append(SESSION_KEYS[ch])
        else:
            rest += ch
        i += 1
    if rest:
        forward(rest)
    return commands
