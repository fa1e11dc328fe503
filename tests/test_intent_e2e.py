"""The intent service as a real process over a real Zenoh router.

- a third-party plugin in its own (tiny, installed-on-PYTHONPATH) package is discovered through
  its entry point and its samples reach Zenoh, with no change to the service;
- a decoded-neural recording replayed in real time comes out as the right DirectionIntents in
  this (separate) process, and the latency from the sample's source stamp to the direction
  message is measured next to a raw one-way Zenoh hop through the same router.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tokensteer_proto import codec
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import DIRECTION_VECTORS, DirectionIntent, RawIntentSample
from tokensteer_proto.settings import ZenohSettings
from tokensteer_proto.testing import LAG_S, service_env, wait_alive, wait_until

pytestmark = pytest.mark.e2e  # starts processes over a real Zenoh router (the quick tier skips it)

pytest.importorskip("tokensteer_intent")
pytest.importorskip("tokensteer_plugin_neural_replay")

THIRD_PARTY = textwrap.dedent('''
    """A third-party intent plugin: blinks between left and right."""
    import time
    from tokensteer_intent.plugin import IntentInput

    class Blinker:
        """Presses left, then right, each for `hold_s`, `cycles` times (option `cycles`)."""
        def __init__(self, options):
            self.cycles = int(options.get("cycles", 3))
            self.closed = False
        def start(self, context):
            context.log.info("blinker ready")
        def samples(self):
            for _ in range(self.cycles):
                for d in ("left", "right"):
                    end = time.time() + 0.3
                    while time.time() < end and not self.closed:
                        yield IntentInput.discrete(d, 0.9)
                        time.sleep(0.02)
            yield IntentInput.release()
        def close(self):
            self.closed = True
''')


def _install_tiny_package(root: Path) -> Path:
    """What `pip install` of a one-module distribution leaves behind: the module and its dist-info."""
    (root / "blinker_plugin.py").write_text(THIRD_PARTY)
    info = root / "tokensteer_blinker-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: tokensteer-blinker\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[tokensteer.intent_plugins]\nblinker = blinker_plugin:Blinker\n")
    return root


class Collector:
    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.items: queue.Queue[tuple[float, str, object]] = queue.Queue()
        self._subs = [
            session.declare_subscriber(keys.intent_direction, lambda s: self.items.put(
                (time.time(), "dir", codec.decode(s.payload.to_bytes(), DirectionIntent)))),
            session.declare_subscriber(keys.intent_raw(), lambda s: self.items.put(
                (time.time(), "raw", codec.decode(s.payload.to_bytes(), RawIntentSample)))),
        ]

    def drain(self) -> list[tuple[float, str, object]]:
        out = []
        while True:
            try:
                out.append(self.items.get_nowait())
            except queue.Empty:
                return out


def _start(router, namespace, instance, **env):
    return subprocess.Popen([sys.executable, "-m", "tokensteer_intent"], env=service_env(router, namespace, instance, **env),
                            stderr=subprocess.PIPE, text=True)


def _stop(proc) -> str:
    proc.terminate()
    _, err = proc.communicate(timeout=LAG_S)
    assert proc.returncode == 0, err[-3000:]
    return err


def test_third_party_plugin_is_discovered_and_reaches_zenoh(router, namespace, client, tmp_path):
    pkg = _install_tiny_package(tmp_path)
    keys = Keys(namespace)
    col = Collector(client, keys)
    path = os.pathsep.join([str(pkg), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    proc = _start(router, namespace, "intent-3p", TOKENSTEER_INTENT_PLUGINS="blinker",
                  TOKENSTEER_PLUGIN_OPTIONS='{"blinker": {"cycles": 2}}', PYTHONPATH=path)
    try:
        wait_alive(client, keys.alive("intent"), proc=proc)
        deadline = time.time() + 20 + LAG_S
        seen: list[str] = []
        raw_sources = set()
        while time.time() < deadline and "released-after-right" not in seen:
            for _, kind, msg in col.drain():
                if kind == "raw":
                    raw_sources.add(msg.source)
                elif msg.active and (not seen or seen[-1] != msg.direction):
                    seen.append(msg.direction)
                elif not msg.active and seen and seen[-1] == "right":
                    seen.append("released-after-right")
            time.sleep(0.05)
    finally:
        err = _stop(proc)
    assert raw_sources == {"blinker"}
    assert seen == ["left", "right", "left", "right", "released-after-right"], seen
    assert '"plugin": "blinker"' in err and "blinker_plugin:Blinker" in err


def _one_way_zenoh(router: list[str], keys: Keys, n: int = 200) -> np.ndarray:
    """One-way latency (s) of a ~100-byte put through the router between two client sessions."""
    conf = lambda: ZenohSettings(mode="client", connect=router).to_config()  # noqa: E731
    got: queue.Queue[tuple[float, float]] = queue.Queue()
    with zenoh.open(conf()) as a, zenoh.open(conf()) as b:
        key = f"{keys.prefix}/bench/oneway"
        sub = b.declare_subscriber(key, lambda s: got.put((time.time(), float(s.payload.to_bytes()[:20]))))

        def probe() -> bool:  # the route is up once a put arrives
            a.put(key, f"{time.time():.6f}".ljust(100).encode())
            return not got.empty()

        wait_until(probe, message="no put reached the subscriber", interval_s=0.05)
        while not got.empty():
            got.get()
        for _ in range(n):
            a.put(key, f"{time.time():.6f}".ljust(100).encode())
            time.sleep(0.005)  # the sending rate
        wait_until(lambda: got.qsize() >= n, message=lambda: f"{got.qsize()} of {n} puts arrived")
        sub.undeclare()
    lat = []
    while not got.empty():
        t, sent = got.get()
        lat.append(t - sent)
    return np.array(lat)


@pytest.mark.parametrize("reaches", [pytest.param(2, id="short"), pytest.param(12, id="long", marks=pytest.mark.slow)])
def test_replayed_neural_recording_becomes_direction_intents(router, namespace, client, tmp_path, reaches):
    from tokensteer_plugin_neural_replay.generate import GeneratorSettings, generate
    from tokensteer_plugin_neural_replay.recording import save

    short = reaches <= 2
    settings = GeneratorSettings(seed=3, reach_s=(2.0, 2.5) if short else (4.0, 6.0),
                                 rest_s=(1.2, 1.5) if short else (4.0, 7.0), calibration_s=60)
    rec = generate(settings, n_reaches=reaches)
    path = save(rec, tmp_path / "rec.npz")
    keys = Keys(namespace)
    col = Collector(client, keys)
    proc = _start(router, namespace, "intent-nr", TOKENSTEER_INTENT_PLUGINS="neural_replay",
                  TOKENSTEER_PLUGIN_OPTIONS__NEURAL_REPLAY__PATH=str(path))
    try:
        wait_alive(client, keys.alive("intent"), proc=proc)
        events: list[tuple[float, str, object]] = []
        # the recording's end: its raw release, then the filtered release that follows it
        ended = lambda: next((t for t, k, m in events if k == "raw" and m.kind == "release"), None)  # noqa: E731
        wait_until(lambda: events.extend(col.drain()) or (ended() is not None and any(
            k == "dir" and t >= ended() and not m.active for t, k, m in events)), rec.duration_s + 15 + LAG_S, interval_s=0.05)
    finally:
        _stop(proc)
    raws = [(t, m) for t, k, m in events if k == "raw"]
    dirs = [(t, m) for t, k, m in events if k == "dir"]
    assert len(raws) >= len(rec.t) * 0.9
    # the reaches come out, in order, as the intended directions
    reaches = [rec.labels[i] for i in range(1, len(rec.labels)) if rec.labels[i] != "rest" and rec.labels[i - 1] == "rest"]
    # a decoded velocity steers along its own vector (output "auto"); its nearest named direction
    nearest = lambda v: max(DIRECTION_VECTORS, key=lambda n: float(np.dot(DIRECTION_VECTORS[n], v)))  # noqa: E731
    activations = [nearest(m.vector) for i, (_, m) in enumerate(dirs) if m.active and (i == 0 or not dirs[i - 1][1].active)]
    assert activations == reaches, (activations, reaches)
    assert not dirs[-1][1].active
    # latency: receive time of each direction message - source stamp of the newest raw sample before it
    lat_all, lat_change = [], []
    newest = None
    prev_key = None
    for t, kind, m in events:
        if kind == "raw":
            newest = m.source_stamp
        elif newest is not None:
            lat_all.append(t - newest)
            key = (m.active, nearest(m.vector) if m.active else None)
            if key != prev_key:
                lat_change.append(t - newest)
            prev_key = key
    zenoh_one_way = _one_way_zenoh(router, keys)
    lat_all, lat_change = np.array(lat_all) * 1e3, np.array(lat_change) * 1e3
    base = np.median(zenoh_one_way) * 1e3
    report = {
        "direction_msgs": len(lat_all), "latency_ms_median": float(np.median(lat_all)),
        "latency_ms_p99": float(np.percentile(lat_all, 99)),
        "change_msgs": len(lat_change), "change_latency_ms_median": float(np.median(lat_change)),
        "change_latency_ms_p99": float(np.percentile(lat_change, 99)),
        "zenoh_one_way_ms_median": float(base), "zenoh_one_way_ms_p99": float(np.percentile(zenoh_one_way, 99) * 1e3),
        "median_as_multiple_of_zenoh_one_way": float(np.median(lat_all) / base),
    }
    print("\nintent e2e latency:", json.dumps(report, indent=1))
    out = os.environ.get("TOKENSTEER_BENCH_OUT")
    if out:
        Path(out).write_text(json.dumps(report, indent=1))
    # the latency is measured and reported, not asserted: on a shared, loaded machine it says more
    # about the machine than about the service (STYLE: timings go in benchmarks)
