"""Key press -> first steered action executed, with and without the sim's interrupt, on the
embedded policy; and the steering path against a raw Zenoh ping-pong measured in the same run.

    uv run python benchmarks/bench_steer_latency.py [--presses 15] [--out runs/bench/steer_latency.json]

The deployment is `tokensteer steer`'s (router, intent with the keyboard plugin reading a FIFO,
kinematics, the embedded policy, the sim at 15 Hz wall clock), without the view. Keys are
written into the keyboard plugin's FIFO exactly as `tokensteer steer` forwards them: an arrow
held for 1.2 s (auto-repeat every 33 ms; held on, up to 5 s, until a steered action has been
executed, as a person holds a key until the arm moves), then space (release), then a pause of
0.7-1.5 s so presses fall at every phase of the chunk cycle. Directions alternate forward/back so the arm
stays in the workspace. Measured per press, all on this machine's wall clock:
- key -> first steered action: the key's write into the FIFO -> the stamp of the first RobotState
  whose executed action came from a chunk steered in the pressed direction;
- steering path: the RawIntentSample's stamp (the intent service has the sample) -> the first
  SteeringTokens of that direction arriving at this process, a client of the same router as the
  policy (same hops: intent -> router -> kinematics -> router -> here);
- key -> tokens: the key's write -> the same arrival;
- raw Zenoh round trip: 1 KiB bytes to an echo process and back through the same router, no
  codec, interleaved with the presses.
Where the time goes (same clock, the senders' stamps): the steering path splits into the intent
service (raw sample -> its DirectionIntent), kinematics (DirectionIntent -> the SteeringTokens'
stamp, taken after they are computed: one hop, decoding, J+ and FAST encoding) and the last hop
(tokens' stamp -> arrival here); key -> action splits into key -> tokens, the decode of the first
steered chunk (its DecodeTrace) and the rest (the decode already in flight, rendering the
observation, hops, the wait for the sim's next control step).
"""

from __future__ import annotations

import argparse
import json
import queue
import random
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import zenoh

from tokensteer.client import Deployment, PolicySetup, SimSetup
from tokensteer.launcher import client_settings, state_dir
from tokensteer.steer import KeyPipe, SteerOptions, steer_settings
from tokensteer_proto import codec, robot
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import DecodeTrace, DirectionIntent, EpisodeEvent, RawIntentSample, RobotState, SteeringTokens

ARROWS = {"forward": b"\x1b[A", "back": b"\x1b[B"}


def echo(router: str, namespace: str) -> None:
    """The ping-pong's other end: every ping is put back, bytes untouched."""
    keys = Keys(namespace)
    with zenoh.open(client_settings([router]).to_config()) as s:
        pong = s.declare_publisher(keys.bench("pong"))
        s.declare_subscriber(keys.bench("ping"), lambda x: pong.put(x.payload.to_bytes()))
        threading.Event().wait()


class Probe:
    """Everything this process hears, stamped on arrival (the Zenoh callback only enqueues)."""

    def __init__(self, z: zenoh.Session, keys: Keys) -> None:
        self.keys = keys
        self.states: list[RobotState] = []
        self.tokens: list[tuple[float, SteeringTokens]] = []
        self.raw: list[RawIntentSample] = []
        self.traces: list[DecodeTrace] = []
        self.directions: list[DirectionIntent] = []
        self.ends: list[EpisodeEvent] = []
        self._q: queue.Queue[tuple[float, str, bytes]] = queue.Queue()
        self.pongs: queue.Queue[float] = queue.Queue()
        put = lambda s: self._q.put((time.time(), str(s.key_expr), s.payload.to_bytes()))  # noqa: E731
        self._subs = [z.declare_subscriber(k, put) for k in (keys.robot_state, keys.steering_tokens, keys.intent_raw("*"),
                                                             keys.policy_trace, keys.sim_events, keys.intent_direction)]
        self._subs.append(z.declare_subscriber(keys.bench("pong"), lambda s: self.pongs.put(time.perf_counter())))
        self.ping = z.declare_publisher(keys.bench("ping"))

    def pump(self) -> None:
        while not self._q.empty():
            at, key, payload = self._q.get()
            if key == self.keys.robot_state:
                self.states.append(codec.decode(payload, RobotState))
            elif key == self.keys.steering_tokens:
                self.tokens.append((at, codec.decode(payload, SteeringTokens)))
            elif key == self.keys.policy_trace:
                self.traces.append(codec.decode(payload, DecodeTrace))
            elif key == self.keys.intent_direction:
                self.directions.append(codec.decode(payload, DirectionIntent))
            elif key == self.keys.sim_events:
                ev = codec.decode(payload, EpisodeEvent)
                if ev.kind in ("success", "timeout", "stopped", "error"):
                    self.ends.append(ev)
            else:
                self.raw.append(codec.decode(payload, RawIntentSample))

    def round_trip(self, payload: bytes = bytes(1024)) -> float:
        t0 = time.perf_counter()
        self.ping.put(payload)
        return self.pongs.get(timeout=5.0) - t0


def _ms(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else (b - a) * 1e3


def measure(interrupt: bool, presses: int, rng: random.Random, report, chunk_timeout_s: float, hold_s: float = 1.2,
            max_hold_s: float = 5.0, startup_timeout_s: float | None = None) -> dict:
    options = SteerOptions(interrupt=interrupt, viewer="none", max_steps=100_000, startup_timeout_s=startup_timeout_s)
    namespace = f"bench-steer-{uuid.uuid4().hex[:8]}"
    run_dir = state_dir() / "runs" / namespace
    run_dir.mkdir(parents=True, exist_ok=True)
    pipe = KeyPipe(run_dir / "keys.fifo")
    # a longer chunk deadline than the sim's 0.5 s: on a loaded CPU a decode can take longer, and then
    # nothing would execute at all; the decode time is reported next to the latencies
    settings = steer_settings(options, pipe.path, namespace, view=False, sim=SimSetup(chunk_timeout_s=chunk_timeout_s),
                              policy=PolicySetup(infer_max_wait_s=chunk_timeout_s * 0.6))
    dep = Deployment(replace(settings, state_file=None), report=lambda line: None, sender="bench")
    echo_proc = None
    try:
        dep.start()
        z, keys = dep.session, dep.keys
        echo_proc = subprocess.Popen([sys.executable, __file__, "--echo", dep.router_endpoints[0], namespace])
        probe = Probe(z, keys)
        dep.policy_spec()

        def start(seed: int, stepping_s: float = 1.0, deadline_s: float = 120.0) -> None:
            """Start an episode and return once it has stepped `stepping_s` (a press before the
            sim steps measures the episode's start, not the latency)."""
            started = dep.start_episode("block_bowl", seed, max_steps=100_000)
            end = time.monotonic() + deadline_s
            while sum(s.episode_id == started.episode_id for s in probe.states) < stepping_s * robot.CONTROL_HZ:
                if time.monotonic() > end:
                    raise TimeoutError(f"episode {started.episode_id} did not step within {deadline_s:.0f} s")
                time.sleep(0.05)
                probe.pump()

        start(0)
        for _ in range(50):  # the echo is up when it answers
            try:
                probe.round_trip()
                break
            except queue.Empty:
                continue
        rows, rtts, episodes_ended = [], [], 0
        for i in range(presses):
            direction = "forward" if i % 2 == 0 else "back"
            probe.pump()
            if len(probe.ends) > episodes_ended:  # the policy finished the task (or it timed out): a new one
                episodes_ended = len(probe.ends)
                start(i + 1)
            time.sleep(rng.uniform(0.7, 1.5))
            rtts += [probe.round_trip() for _ in range(5)]
            key_at = time.time()
            steered = lambda: next((s.stamp for s in probe.states  # noqa: E731
                                    if s.stamp >= key_at and s.steered and s.direction == direction), None)
            # held (first press, then the terminal's auto-repeat) for `hold_s`, longer until the arm
            # moves steered, as a person holds a key until it acts (at most `max_hold_s`)
            while time.time() < key_at + hold_s or (steered() is None and time.time() < key_at + max_hold_s):
                pipe.write(ARROWS[direction])
                time.sleep(0.033)
                probe.pump()
            pipe.write(b" ")
            time.sleep(1.0)
            probe.pump()
            act = steered()
            tok, made = next(((at, t.stamp) for at, t in probe.tokens if at >= key_at and t.direction == direction), (None, None))
            raw = next((r.stamp for r in probe.raw if r.stamp >= key_at and r.direction == direction), None)
            intent = next((d.stamp for d in probe.directions if d.stamp >= key_at and d.active and d.direction == direction), None)
            first = next((t for t in probe.traces if t.stamp >= key_at and t.forced.sum() > 0 and act is not None
                          and t.step <= next(s.step for s in probe.states if s.stamp == act)), None)
            since = [st for st in probe.states if st.stamp >= key_at]
            forced = [int(t.forced.sum()) for t in probe.traces if t.stamp >= key_at]
            row = {"states": len(since), "steered_states": sum(st.steered for st in since),
                   "holding": sum(st.holding for st in since), "forced_per_chunk": forced,
                   "direction": direction, "key_to_action_ms": None if act is None else (act - key_at) * 1e3,
                   "key_to_tokens_ms": None if tok is None else (tok - key_at) * 1e3,
                   "sample_to_tokens_ms": None if tok is None or raw is None else (tok - raw) * 1e3,
                   "intent_ms": _ms(raw, intent), "kinematics_ms": _ms(intent, made), "last_hop_ms": _ms(made, tok),
                   "steered_decode_ms": None if first is None else first.total_ms}
            rows.append(row)
            report(f"  interrupt={interrupt} press {i + 1}/{presses} {direction}: " +
                   ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items() if k != "direction"))
        spec = dep.policy_spec()
        return {"interrupt": interrupt, "presses": rows, "raw_round_trip_ms": [r * 1e3 for r in rtts],
                "decode_ms": [t.total_ms for t in probe.traces], "episodes": len(probe.ends) + 1,
                "execute_steps": spec.execute_steps, "spec_version": spec.spec_version}
    finally:
        if echo_proc is not None:
            echo_proc.terminate()
            echo_proc.wait(timeout=10)
        dep.stop()
        pipe.close()


def percentiles(values: list[float | None]) -> dict:
    v = np.array([x for x in values if x is not None])
    if not len(v):
        return {"n": 0}
    return {"n": int(len(v)), "missed": len(values) - int(len(v)), "p50": round(float(np.percentile(v, 50)), 2),
            "p95": round(float(np.percentile(v, 95)), 2), "min": round(float(v.min()), 2), "max": round(float(v.max()), 2)}


def _ratio(pairs: list[tuple[float | None, float | None]]) -> float | None:
    """Median of a/b over the presses that have both."""
    v = [a / b for a, b in pairs if a is not None and b]
    return round(float(np.median(v)), 2) if v else None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--presses", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk-timeout", type=float, default=2.0, help="The sim's chunk deadline (s).")
    ap.add_argument("--out", type=Path, default=Path("runs/bench/steer_latency.json"))
    ap.add_argument("--startup-timeout", type=float, default=None,
                    help="Seconds for the services to come up (default: $TOKENSTEER_STARTUP_TIMEOUT_S, else 300; a loaded box is slow).")
    ap.add_argument("--together", action="store_true",
                    help="Run the interrupt-on and -off deployments at the same time (same load for both; half the wall time).")
    ap.add_argument("--echo", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo:
        echo(*a.echo)
        return
    def one(interrupt: bool) -> dict:
        return measure(interrupt, a.presses, random.Random(a.seed), print, a.chunk_timeout, startup_timeout_s=a.startup_timeout)

    if a.together:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(2) as pool:
            runs = list(pool.map(one, (True, False)))
    else:
        runs = [one(interrupt) for interrupt in (True, False)]
    import os

    result = {"machine": f"this 2-core CPU box, shared load (load average at the end {os.getloadavg()[0]:.1f})",
              "chunk_timeout_s": a.chunk_timeout, "runs": []}
    for run in runs:
        rtt = percentiles(run["raw_round_trip_ms"])
        path = percentiles([r["sample_to_tokens_ms"] for r in run["presses"]])
        result["runs"].append({
            "interrupt": run["interrupt"], "execute_steps": run["execute_steps"],
            "key_to_first_steered_action_ms": percentiles([r["key_to_action_ms"] for r in run["presses"]]),
            "key_to_tokens_ms": percentiles([r["key_to_tokens_ms"] for r in run["presses"]]),
            "sample_to_tokens_ms": path, "raw_zenoh_round_trip_ms": rtt,
            "policy_decode_ms": percentiles(run["decode_ms"]), "episodes": run["episodes"],
            "path_stages_ms": {k: percentiles([r[k] for r in run["presses"]]) for k in ("intent_ms", "kinematics_ms", "last_hop_ms")},
            "steered_chunk_decode_ms": percentiles([r["steered_decode_ms"] for r in run["presses"]]),
            "key_to_action_over_decode": _ratio([(r["key_to_action_ms"], r["steered_decode_ms"]) for r in run["presses"]]),
            "steering_path_over_round_trip": round(path["p50"] / rtt["p50"], 1) if path.get("n") and rtt.get("n") else None,
            "presses": run["presses"]})
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=2))
    for r in result["runs"]:
        print(f"interrupt={r['interrupt']} (execute {r['execute_steps']} a chunk): key -> first steered action "
              f"{r['key_to_first_steered_action_ms']}; sample -> tokens {r['sample_to_tokens_ms']}; "
              f"raw round trip {r['raw_zenoh_round_trip_ms']}; path / round trip (p50) {r['steering_path_over_round_trip']}x; "
              f"policy decode {r['policy_decode_ms']}; path stages {r['path_stages_ms']}; "
              f"key -> action / the steered chunk's decode (median) {r['key_to_action_over_decode']}")
    print(f"written to {a.out}")


if __name__ == "__main__":
    main()
