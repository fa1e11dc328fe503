"""The keyboard intent plugin: a plain terminal (no X), works under tmux and over ssh."""

from __future__ import annotations

import atexit
import os
import select
import termios
import threading
import time
import tty
from collections.abc import Iterator, Mapping
from typing import Any

from tokensteer_intent.errors import PluginError
from tokensteer_intent.plugin import IntentInput, PluginContext

from .keys import HELP, HoldTracker, KeyParser


def _flag(value: Any) -> bool:
    return value if isinstance(value, bool) else str(value).strip().lower() in ("1", "true", "yes", "on")


class KeyboardPlugin:
    """Steer from the keyboard: arrows/WASD left/right/forward/back, R/F up/down, space release.

    A held key is a sustained intent (terminals send no key-up: a key counts as held while its
    auto-repeats keep arriving). Options:
        input          terminal to read (default /dev/tty, the controlling terminal)
        rate_hz        re-send rate of a held direction (default 20)
        first_hold_s   how long one press holds before auto-repeat must take over (default 0.6)
        repeat_hold_s  how long a repeat holds (default 0.15)
        latch          true: a press holds until space or another key (default false)
    The terminal is put in cbreak mode (Ctrl-C still works) and restored on close, at the end of
    `samples()` even after an error, and at interpreter exit.
    """

    SELFTEST_OPTIONS = {"input": os.devnull}

    def __init__(self, options: Mapping[str, Any]) -> None:
        self.input = str(options.get("input", "/dev/tty"))
        self.rate_hz = float(options.get("rate_hz", 20.0))
        self.tracker = HoldTracker(float(options.get("first_hold_s", 0.6)), float(options.get("repeat_hold_s", 0.15)),
                                   _flag(options.get("latch", False)))
        self.parser = KeyParser()
        self._fd: int | None = None
        self._saved: list | None = None
        self._closed = threading.Event()
        self._wake_r, self._wake_w = -1, -1
        self._lock = threading.Lock()
        self._running = False

    def start(self, context: PluginContext) -> None:
        self.context = context
        try:
            self._fd = os.open(self.input, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise PluginError(context.name, f"cannot open terminal {self.input}: {exc.strerror}") from exc
        self._wake_r, self._wake_w = os.pipe()
        if os.isatty(self._fd):
            self._saved = termios.tcgetattr(self._fd)
            atexit.register(self._restore)
            tty.setcbreak(self._fd)
            try:
                with open("/dev/tty" if self.input == "/dev/tty" else self.input, "w") as out:
                    out.write(HELP + "\r\n")
            except OSError:
                pass
        context.log.info("keyboard ready", extra={"input": self.input, "tty": self._saved is not None})

    def _restore(self) -> None:
        with self._lock:
            if self._fd is not None and self._saved is not None:
                try:
                    termios.tcsetattr(self._fd, termios.TCSANOW, self._saved)  # never wait on output
                except termios.error:
                    pass
                self._saved = None

    def samples(self) -> Iterator[IntentInput]:
        if self._fd is None:
            return
        self._running = True
        try:
            yield from self._read_loop()
        finally:
            self._restore()
            self._release_fds()

    def _release_fds(self) -> None:
        with self._lock:
            for fd in (self._fd, self._wake_r, self._wake_w):
                if fd is not None and fd >= 0:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
            self._fd, self._wake_r, self._wake_w = None, -1, -1

    def _read_loop(self) -> Iterator[IntentInput]:
        period = 1.0 / self.rate_hz
        next_send = float("inf")
        while not self._closed.is_set():
            now = time.time()
            deadlines = [d for d in (self.tracker.next_deadline(), next_send if self.tracker.held else None) if d]
            timeout = max(0.0, min(deadlines) - now) if deadlines else 0.5
            ready, _, _ = select.select([self._fd, self._wake_r], [], [], timeout)
            now = time.time()
            events = []
            if self._fd in ready:
                try:
                    data = os.read(self._fd, 256)
                except BlockingIOError:
                    data = None
                if data == b"":  # end of input (a file or a hung-up terminal)
                    if self.tracker.held is not None:
                        yield IntentInput.release(now)
                    return
                for key in self.parser.feed(data or b""):
                    events += self.tracker.key(key, now)
            events += self.tracker.poll(now)
            for ev in events:
                if ev.kind == "press":
                    yield IntentInput.discrete(ev.direction, 1.0, now)
                    next_send = now + period
                else:
                    yield IntentInput.release(now)
                    next_send = float("inf")
            if self.tracker.held is not None and now >= next_send:
                yield IntentInput.discrete(self.tracker.held, 1.0, now)
                next_send = now + period

    def close(self) -> None:
        self._closed.set()
        with self._lock:
            if self._wake_w >= 0:
                try:
                    os.write(self._wake_w, b"x")
                except OSError:
                    pass
        self._restore()
        if not self._running:
            self._release_fds()
