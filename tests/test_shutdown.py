"""SIGTERM always stops a service, wherever its loop happens to be.

A signal handler that set the loop's Event could land while the main thread held that Event's
lock (inside `clear()` or `wait()`) and hang the process for good; the handler now hands the stop
to a thread. A 1 ms heartbeat makes the loop clear its Event ~1,000 times a second, so a
signal arriving at random times hits that window often.
"""

import random
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tokensteer_proto.keys import Keys
from tokensteer_proto.testing import service_env, unique_namespace, wait_alive

pytestmark = pytest.mark.e2e  # starts processes over a real Zenoh router (the quick tier skips it)

ECHO = Path(__file__).resolve().parent / "support" / "echo_service.py"


def test_sigterm_at_random_moments_always_stops_the_service(router, client):
    rng = random.Random(0)
    for attempt in range(8):
        namespace = unique_namespace("stop")
        proc = subprocess.Popen([sys.executable, str(ECHO)], stderr=subprocess.DEVNULL,
                                env=service_env(router, namespace, "echo-1", TOKENSTEER_ECHO_TO=unique_namespace("sink"),
                                                TOKENSTEER_HEARTBEAT_S="0.001"))
        try:
            wait_alive(client, Keys(namespace).alive("echo"))
            time.sleep(rng.uniform(0.0, 0.3))
            proc.terminate()
            assert proc.wait(timeout=10) == 0, f"attempt {attempt}"
        finally:
            if proc.poll() is None:
                proc.kill()
