"""Helpers for tests and benchmarks: an outlet in another process, the plugin run on a thread."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable

from tokensteer_intent.plugin import IntentInput, PluginContext
from tokensteer_plugin_lsl import LslPlugin
from tokensteer_proto.keys import Keys

LAG_S = float(os.environ.get("TOKENSTEER_TEST_LAG_S", 60))


class Outlet:
    """`python -m tokensteer_plugin_lsl.outlet ARGS` in its own process (LSLAPICFG inherited)."""

    def __init__(self, *args: str) -> None:
        self.args = args
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> Outlet:
        self.proc = subprocess.Popen([sys.executable, "-m", "tokensteer_plugin_lsl.outlet", *self.args],
                                     stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        assert line, f"the outlet exited with {self.proc.wait()}"
        self.info = json.loads(line)
        return self

    def signal(self, sig: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.kill()
        if self.proc is not None:
            self.proc.wait(timeout=LAG_S)

    def __exit__(self, *exc: object) -> None:
        self.kill()


class Records(logging.Handler):
    """Log records of the plugin, with their `extra` fields."""

    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def messages(self) -> list[str]:
        return [r.getMessage() for r in self.records]


class Running:
    """The plugin started and its samples() pumped on a thread into `items`."""

    def __init__(self, options: dict) -> None:
        self.plugin = LslPlugin({"resolve_timeout_s": 10, **options})
        self.log = logging.getLogger(f"lsl-test-{id(self)}")
        self.log.setLevel(logging.INFO)
        self.records = Records()
        self.log.addHandler(self.records)
        self.context = PluginContext("lsl", options, Keys("t"), self.log)
        self.items: list[IntentInput] = []
        self.error: list[BaseException] = []

    def __enter__(self) -> Running:
        self.plugin.start(self.context)
        self.thread = threading.Thread(target=self._pump, daemon=True)
        self.thread.start()
        return self

    def _pump(self) -> None:
        try:
            for item in self.plugin.samples():
                self.items.append(item)
        except BaseException as exc:
            self.error.append(exc)

    def wait_for(self, what: Callable[[], bool], timeout_s: float = LAG_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not what():
            assert time.monotonic() < deadline, "timed out waiting"
            assert not self.error, self.error
            time.sleep(0.01)

    def kinds(self) -> list[str]:
        return [i.kind for i in self.items]

    def __exit__(self, *exc: object) -> None:
        self.plugin.close()
        self.thread.join(5.0)
        assert not self.thread.is_alive(), "samples() did not return after close()"
