"""`tokensteer bci-demo`: the services with the lsl plugin on the decoder's velocity stream, and
steered episodes — the task program of a BCI session.

For each episode it starts a `block_bowl` episode and sends the user the marker `reach <heading>
<seconds>`; the user's neurons fire, the decoder decodes, the plugin publishes, and the intent,
kinematics and policy services steer with the decoded vector (its direction *and* speed).
`--spawn` also starts `bci-neural` and `bci-decoder` as child processes (one command).
"""

from __future__ import annotations

import json
import math
import queue
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pylsl

from tokensteer_plugin_lsl import loopback
from tokensteer_proto import codec
from tokensteer_proto.messages import SteeringTokens

from ..client import Deployment, DeploymentSettings, IntentSetup, PolicySetup, SimSetup
from . import streams


@dataclass(frozen=True)
class BciDemoOptions:
    """What `tokensteer bci-demo` runs."""

    heading_deg: float = 20.0
    """Where the user reaches: degrees from forward toward left (base frame, level)."""
    reach_s: float = 1.5
    """How long the user reaches at the start of each episode (s)."""
    episodes: int = 1
    seed: int = 0
    magnitude: float = 1.0
    """m/s at the decoder's full speed (1.0 normalized); the decoded speed scales it."""
    window_start: int = 0
    window_width: int = 2
    max_steps: int = 600
    out_dir: Path = Path("runs/bci-demo")
    spawn: bool = False
    """Also start the neural source and the decoder here."""
    rate_hz: float = 250.0
    """With --spawn: the neural stream's rate (50-1,000 Hz)."""
    calibration_s: float = 30.0
    """With --spawn: the calibration block's length (s)."""
    wait_s: float = 300.0
    """How long to wait for the decoder's velocity stream (it appears after the calibration block)."""
    policy: PolicySetup = field(default_factory=PolicySetup)


def _spawn(module: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tokensteer", module, *args])


def _wait_for_decoder(timeout_s: float, procs: list[subprocess.Popen], report: Callable[[str], None]) -> None:
    report(f"waiting for the decoder's stream {streams.DECODED!r} (after its calibration block)")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pylsl.resolve_bypred(f"name='{streams.DECODED}'", 1, 1.0):
            return
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"{' '.join(map(str, p.args[2:4]))} exited with code {p.returncode}")
    raise RuntimeError(f"no decoder stream {streams.DECODED!r} within {timeout_s:.0f} s: start `tokensteer "
                       f"bci-decoder` and `tokensteer bci-neural` (or use --spawn)")


def deployment_settings(options: BciDemoOptions) -> DeploymentSettings:
    """The deployment `tokensteer up` starts, with the intent service on the lsl plugin."""
    lsl = {"name": streams.DECODED, "x": "vx", "y": "vy", "z": "vz", "channel_count": 3, "resolve_timeout_s": 30}
    return DeploymentSettings(intent=IntentSetup(plugins=("lsl",), plugin_options={"lsl": lsl}, magnitude=options.magnitude),
                              policy=PolicySetup(policy=options.policy.policy, tiny=options.policy.tiny,
                                                 window_start=options.window_start, window_width=options.window_width),
                              sim=SimSetup(real_time=True), prefix="bci")


def episode_summary(options: BciDemoOptions, target: np.ndarray, tokens: list[SteeringTokens], watched) -> dict:
    """What one episode did: the decoded steering vector against the intended heading, and the result."""
    steered = [t for t in tokens if t.episode_id == watched.episode_id]
    vectors = np.array([t.vector for t in steered]) if steered else np.zeros((0, 3))
    mean = vectors.mean(axis=0) if len(vectors) else None
    angle = None
    if mean is not None and np.linalg.norm(mean) > 1e-9:
        angle = math.degrees(math.acos(float(np.clip(mean @ target / np.linalg.norm(mean), -1.0, 1.0))))
    detail = dict(watched.end.detail) if watched.end else {}
    path = np.array([s.ee_position for s in watched.states]) if watched.states else np.zeros((0, 3))
    return {
        "heading_deg": options.heading_deg,
        "steering_messages": len(steered),
        "steered_chunks": sum(1 for t in watched.traces if t.forced.any()),
        "tokens_injected": watched.forced_tokens,
        "tokens_total": watched.total_tokens,
        "mean_steering_vector": None if mean is None else [round(float(c), 3) for c in mean / np.linalg.norm(mean)],
        "steering_error_deg": None if angle is None else round(angle, 1),
        "mean_speed_m_s": None if not steered else round(float(np.mean([t.magnitude for t in steered])), 3),
        "named_directions_in_tokens": sorted({t.direction for t in steered if t.direction}),
        "block_picked": detail.get("picked_direction"),
        "success": bool(detail.get("success", False)),
        "end": watched.end.kind if watched.end else "no end event",
        "steps": watched.end.step if watched.end else None,
        "tool_travel_m": None if len(path) < 2 else [round(float(c), 3) for c in path[-1] - path[0]],
    }


def run_bci_demo(options: BciDemoOptions, report: Callable[[str], None] = print) -> dict:
    """Run the demo's episodes; returns (and writes to out_dir/summary.json) what happened."""
    cfg = loopback.configure(streams.SESSION)
    report(f"LSL configuration {cfg} (session {loopback.session_of(cfg)})")
    procs: list[subprocess.Popen] = []
    try:
        if options.spawn:
            procs.append(_spawn("bci-decoder"))
            time.sleep(1.0)  # the decoder must see the calibration block from its start
            procs.append(_spawn("bci-neural", "--rate", f"{options.rate_hz:g}", "--calibration-s",
                                f"{options.calibration_s:g}"))
        _wait_for_decoder(options.wait_s, procs, report)
        info = pylsl.StreamInfo(streams.TASK, "Markers", 1, pylsl.IRREGULAR_RATE, pylsl.cf_string, streams.TASK)
        markers = pylsl.StreamOutlet(info)
        target = streams.heading(options.heading_deg)
        results = []
        with Deployment(deployment_settings(options), report=report) as dep:
            got: queue.Queue[SteeringTokens] = queue.Queue()
            sub = dep.session.declare_subscriber(dep.keys.steering_tokens,
                                                 lambda s: got.put(codec.decode(s.payload.to_bytes(), SteeringTokens)))
            markers.wait_for_consumers(10.0)
            for k in range(options.episodes):
                with dep.stream() as stream:
                    dep.set_control(enabled=True, window_start=options.window_start, window_width=options.window_width)
                    started = dep.start_episode("block_bowl", options.seed + k, max_steps=options.max_steps)
                    markers.push_sample([streams.Reach(target, options.reach_s).marker()])
                    report(f"episode {started.episode_id}: the user reaches {options.heading_deg:g} deg from forward "
                           f"toward left for {options.reach_s} s")
                    watched = dep.watch(stream, started, max_steps=options.max_steps)
                tokens = []
                while not got.empty():
                    tokens.append(got.get_nowait())
                results.append(episode_summary(options, target, tokens, watched))
                report(json.dumps(results[-1]))
            sub.undeclare()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)
    summary = {"model": dep.model, "episodes": results}
    options.out_dir.mkdir(parents=True, exist_ok=True)
    (options.out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
