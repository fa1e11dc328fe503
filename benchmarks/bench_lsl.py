"""LSL in: latency of an LSL sample to DirectionIntent and to SteeringTokens, beside a raw LSL round
trip and a raw Zenoh round trip measured in the same run, and what a 1 kHz stream loses in 60 s.

    OMP_NUM_THREADS=1 uv run python benchmarks/bench_lsl.py [--seconds 60] [--rate 1000]

- raw LSL round trip: this process pushes a stamp on an outlet; an echo process (its own inlet
  and outlet) sends it straight back; this process's inlet reads it (`--n` pings, 10 ms apart).
- raw Zenoh round trip: two sessions of this process through the deployment's router, ping/pong.
- the deployment: router, kinematics, intent (lsl plugin, default settings: means sent at <= 50 Hz) and the
  policy service (the embedded policy answers kinematics' spec; no sim: this process publishes
  the robot state at 15 Hz). An outlet process streams a velocity that turns 60 deg/s at `--rate`
  Hz with a `counter` channel. Latency of a DirectionIntent = its arrival here - the source stamp
  (the newest LSL sample's push time, by LSL's clock correction) of the raw sample published just
  before it; of SteeringTokens = their arrival - that stamp for the first tokens of each new command.
- loss: samples pushed (the outlet's count) against those the plugin received (its `counter` gaps
  are LSL's losses), refused (stale/backwards/...), sent on as bins, and taken by the service.
Prints one JSON report; timings are the machine's: report `uptime` with them.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from tokensteer_plugin_lsl import loopback

loopback.isolate()  # loopback only, a session of this run's own: before anything uses LSL

import pylsl  # noqa: E402
import zenoh  # noqa: E402

from tokensteer.client import Deployment, DeploymentSettings, IntentSetup  # noqa: E402
from tokensteer_proto import codec, robot  # noqa: E402
from tokensteer_proto.messages import DirectionIntent, RawIntentSample, RobotState, SteeringTokens  # noqa: E402
from tokensteer_proto.settings import ZenohSettings  # noqa: E402
from tokensteer_plugin_lsl.testing import Outlet  # noqa: E402


def pct(values_s: list[float]) -> dict[str, float | None]:
    ms = np.asarray(values_s) * 1e3
    if not len(ms):
        return {"n": 0, "p50_ms": None, "p95_ms": None}
    return {"n": int(len(ms)), "p50_ms": round(float(np.median(ms)), 3), "p95_ms": round(float(np.percentile(ms, 95)), 3)}


def echo(name: str) -> None:
    """Echo process: read `name`-ping, push each value straight back on `name`-pong."""
    back = pylsl.StreamOutlet(pylsl.StreamInfo(f"{name}-pong", "Bench", 1, 0, pylsl.cf_double64, f"{name}-pong"))
    inlet = pylsl.StreamInlet(pylsl.resolve_bypred(f"name='{name}-ping'", 1, 60)[0], recover=False)
    print("echo up", flush=True)
    while True:
        try:
            sample, _ = inlet.pull_sample(timeout=5.0)
        except pylsl.util.LostError:
            return
        if sample is None:
            return
        back.push_sample(sample)


def lsl_round_trip(n: int) -> list[float]:
    name = f"bench-rtt-{os.getpid()}"
    ping = pylsl.StreamOutlet(pylsl.StreamInfo(f"{name}-ping", "Bench", 1, 0, pylsl.cf_double64, f"{name}-ping"))
    proc = subprocess.Popen([sys.executable, __file__, "--echo", name], stdout=subprocess.PIPE, text=True)
    try:
        proc.stdout.readline()
        inlet = pylsl.StreamInlet(pylsl.resolve_bypred(f"name='{name}-pong'", 1, 60)[0])
        inlet.open_stream(30)
        ping.wait_for_consumers(30)
        rtts = []
        for _ in range(n):
            ping.push_sample([pylsl.local_clock()])
            sample, _ = inlet.pull_sample(timeout=5.0)
            if sample is not None:
                rtts.append(pylsl.local_clock() - sample[0])
            time.sleep(0.01)
        return rtts
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def zenoh_round_trip(router: list[str], prefix: str, n: int) -> list[float]:
    conf = lambda: ZenohSettings(mode="client", connect=router).to_config()  # noqa: E731
    got: queue.Queue[float] = queue.Queue()
    with zenoh.open(conf()) as a, zenoh.open(conf()) as b:
        sub_b = b.declare_subscriber(f"{prefix}/bench/ping", lambda s: b.put(f"{prefix}/bench/pong", s.payload.to_bytes()))
        sub_a = a.declare_subscriber(f"{prefix}/bench/pong", lambda s: got.put(time.perf_counter() - float(s.payload.to_bytes())))
        time.sleep(0.5)
        out = []
        for _ in range(n):
            a.put(f"{prefix}/bench/ping", f"{time.perf_counter():.9f}".ljust(100).encode())
            try:
                out.append(got.get(timeout=5.0))
            except queue.Empty:
                pass
            time.sleep(0.01)
        sub_a.undeclare()
        sub_b.undeclare()
    return out


def intent_latency(events: list[tuple[float, str, object]]) -> tuple[list[float], list[float]]:
    """(sample -> DirectionIntent, sample -> first SteeringTokens of each new command) in seconds."""
    to_intent, to_tokens, newest = [], [], None
    commands: list[list] = []  # [vector, magnitude, source stamp, tokens seen]
    for t, kind, msg in events:
        if kind == "raw":
            newest = msg.source_stamp
        elif kind == "dir" and newest is not None and msg.active:
            to_intent.append(t - newest)
            if not commands or not _same(commands[-1], msg.vector, msg.magnitude):
                commands.append([np.asarray(msg.vector), msg.magnitude, newest, False])
        elif kind == "tok":
            for c in reversed(commands[-50:]):
                if _same(c, msg.vector, msg.magnitude):
                    if not c[3]:
                        c[3] = True
                        to_tokens.append(t - c[2])
                    break
    return to_intent, to_tokens


def _same(command: list, vector: np.ndarray, magnitude: float) -> bool:
    return float(np.dot(command[0], vector)) > 1.0 - 1e-9 and abs(command[1] - magnitude) < 1e-9


def plugin_counts(log: Path, t0: float, t1: float) -> dict:
    """The lsl plugin's counters over [t0, t1]: the difference of its last stats lines before each."""
    lines = [json.loads(line) for line in log.read_text().splitlines() if '"lsl stats"' in line or '"lsl final"' in line]
    skip = ("t", "level", "logger", "msg", "service", "instance", "plugin")
    at = lambda t: next((r for r in reversed(lines) if r["t"] <= t), {})  # noqa: E731
    start, end = at(t0), at(t1)
    return {k: v - start.get(k, 0) for k, v in end.items() if k not in skip}, round(end.get("t", 0) - start.get("t", 0), 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--n", type=int, default=500, help="pings of each raw round trip")
    p.add_argument("--echo", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.echo:
        echo(a.echo)
        return
    report: dict = {"lsl_round_trip": pct(lsl_round_trip(a.n))}
    name = f"bench-velocity-{os.getpid()}"
    lsl = {"name": name, "x": "vx", "y": "vy", "z": "vz", "counter": "counter", "resolve_timeout_s": 60, "stats_s": 1.0}
    settings = DeploymentSettings(intent=IntentSetup(plugins=("lsl",), plugin_options={"lsl": lsl}, magnitude=0.5),
                                  only=("kinematics", "intent", "policy"), prefix="bench-lsl")
    outlet = Outlet("--name", name, "--vector", "0.8,0,0", "--turn-deg-s", "60", "--rate", f"{a.rate:g}",
                    "--seconds", f"{a.seconds + 600:g}", "--counter").__enter__()
    events: queue.Queue = queue.Queue()
    stop = threading.Event()
    try:
        with Deployment(settings, report=lambda line: print(f"[bench] {line}", file=sys.stderr)) as dep:
            log = dep.launcher.log_dir / "intent.log"
            s = dep.session
            subs = [s.declare_subscriber(key, lambda smp, kind=kind, model=model: events.put(
                (time.time(), kind, codec.decode(smp.payload.to_bytes(), model))))
                for key, kind, model in ((dep.keys.intent_raw(), "raw", RawIntentSample),
                                         (dep.keys.intent_direction, "dir", DirectionIntent),
                                         (dep.keys.steering_tokens, "tok", SteeringTokens))]
            health: dict[str, dict] = {}
            subs.append(s.declare_subscriber(dep.keys.health(), lambda smp: _health(smp, health)))

            def robot_state() -> None:
                seq = 0
                while not stop.wait(1 / 15):
                    seq += 1
                    s.put(dep.keys.robot_state, codec.encode(RobotState.now(
                        "bench", seq, episode_id="bench", joint_position=robot.HOME_Q, joint_velocity=np.zeros(7),
                        gripper_position=0.0, ee_position=np.zeros(3), ee_quat=np.array([1.0, 0, 0, 0]))))

            threading.Thread(target=robot_state, daemon=True).start()
            report["zenoh_round_trip"] = pct(zenoh_round_trip(dep.router_endpoints, dep.keys.prefix, a.n))
            while not events.empty():
                events.get_nowait()
            time.sleep(1.5)  # a stats line and a heartbeat right before the window
            t0, service0 = time.time(), dict(health.get("intent", {}))
            time.sleep(a.seconds)
            t1, service1 = time.time(), dict(health.get("intent", {}))
            time.sleep(1.5)  # the stats line that closes the window
            collected = []
            while not events.empty():
                collected.append(events.get_nowait())
            for sub in subs:
                sub.undeclare()
            stop.set()
        to_intent, to_tokens = intent_latency([e for e in collected if e[0] >= t0])
        report["sample_to_direction_intent"] = pct(to_intent)
        report["sample_to_steering_tokens"] = pct(to_tokens)
        for key in ("sample_to_direction_intent", "sample_to_steering_tokens"):
            for q in ("p50_ms", "p95_ms"):
                for base in ("lsl_round_trip", "zenoh_round_trip"):
                    num, den = report[key][q], report[base][q]
                    report[key][f"{q}_over_{base}"] = None if num is None or not den else round(num / den, 1)
        counts, span = plugin_counts(log, t0, t1)
        report["window"] = {"rate_hz": a.rate, "seconds": round(t1 - t0, 1), "plugin_stats_span_s": span,
                            "expected_samples": int(round(a.rate * span)), "plugin": counts,
                            "service": {k: service1.get(k, 0) - service0.get(k, 0) for k in service1},
                            "raw_samples_heard_here": sum(1 for e in collected if e[1] == "raw" and t0 <= e[0] <= t1)}
    finally:
        outlet.kill()
    print(json.dumps(report, indent=1))


def _health(sample, into: dict) -> None:
    from tokensteer_proto.messages import ServiceHealth

    h = codec.decode(sample.payload.to_bytes(), ServiceHealth)
    into[h.service] = dict(h.counters)


if __name__ == "__main__":
    main()
