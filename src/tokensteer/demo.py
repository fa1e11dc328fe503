"""`tokensteer demo`: every service as a process, one steered `block_bowl` episode, a report.

The deployment is the one `tokensteer up` starts (same compose definitions), with settings for
the demo: the intent service runs the scripted plugin, which — like the paper's injection-window
experiment — holds the direction toward the chosen block for the first second of the episode;
the kinematics service turns it into steering tokens; the policy injects them into its decode
(window b, w); the sim records the episode. The demo watches over Zenoh like any other client
and writes a summary, a top-down trajectory plot and a short video of the exterior camera.
"""

from __future__ import annotations

import json
import queue
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from tokensteer_proto import codec
from tokensteer_proto.errors import DecodeError
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import DecodeTrace, EpisodeCommand, EpisodeEvent, RobotState, SteeringControl
from tokensteer_proto.robot import CONTROL_HZ

from .definitions import ServiceDefinition, load_definitions
from .launcher import Launcher

@dataclass
class DemoOptions:
    direction: str = "forward"
    """Which block to steer toward: left, right, forward or back of the bowl (forward is the
    direction the embedded policy follows reliably; see docs/embedded-policy.md)."""
    seed: int = 0
    magnitude: float = 1.0
    """Steering speed (m/s), as in the paper's injection-window experiment."""
    steer_s: float = 1.0
    """How long the scripted user holds the direction at the start of the episode (s)."""
    window_start: int = 0
    window_width: int = 2
    max_steps: int = 600
    """Episode limit in 15 Hz steps: the block tasks' own (600), as `eval` and `up` use."""
    execute_steps: int | None = None
    """Actions of each chunk the sim executes before the next query; None: what the policy's spec
    asks for (the embedded policy: 4, twice as often as DROID's 8). The sim renders at the size
    the spec says the policy was trained at."""
    out_dir: Path = Path("runs/demo")
    real_time: bool = True


@dataclass
class DemoResult:
    event: EpisodeEvent | None = None
    states: list[RobotState] = field(default_factory=list)
    traces: list[DecodeTrace] = field(default_factory=list)
    recorded: Path | None = None

    @property
    def forced_tokens(self) -> int:
        return int(sum(int(t.forced.sum()) for t in self.traces))

    @property
    def total_tokens(self) -> int:
        return int(sum(len(t.ids) for t in self.traces))


def policy_environment() -> tuple[dict[str, str], str]:
    """Policy settings for the demo and a line saying which model it is."""
    from tokensteer_policy.settings import EMBEDDED_DIR

    if (EMBEDDED_DIR / "checkpoint" / "config.json").is_file():
        return ({"TOKENSTEER_BACKEND": "embedded"},
                f"embedded policy {EMBEDDED_DIR} (trained in this sim; see docs/embedded-policy.md)")
    return ({"TOKENSTEER_BACKEND": "tiny"},
            "NOT BUILT YET: no trained embedded policy is shipped; the policy service runs a RANDOMLY "
            "initialised tiny pi0-FAST, so apart from the steered tokens its motion is meaningless")


def demo_definitions(options: DemoOptions, policy_env: dict[str, str]) -> list[ServiceDefinition]:
    script = f"{options.steer_s} {options.direction}"
    overrides = {
        "intent": {
            "TOKENSTEER_INTENT_PLUGINS": "scripted",
            "TOKENSTEER_PLUGIN_OPTIONS": json.dumps({"scripted": {"script": script, "on_episode": True}}),
            "TOKENSTEER_FILTER__MAGNITUDE": str(options.magnitude),
        },
        "kinematics": {},
        "policy": {**policy_env, "TOKENSTEER_WINDOW_START": str(options.window_start),
                   "TOKENSTEER_WINDOW_WIDTH": str(options.window_width)},
        "sim": {
            "TOKENSTEER_RECORD": "true", "TOKENSTEER_RECORD_ROOT": str((options.out_dir / "recordings").resolve()),
            "TOKENSTEER_REAL_TIME": str(options.real_time).lower(),
        },
    }
    if options.execute_steps is not None:
        overrides["sim"]["TOKENSTEER_EXECUTE_STEPS"] = str(options.execute_steps)
    return [replace(d, environment={**d.environment, **overrides.get(d.name, {})}) for d in load_definitions()]


def watch_episode(session: zenoh.Session, keys: Keys, options: DemoOptions, report: Callable[[str], None]) -> DemoResult:
    """Start the episode and collect states, traces and events until it ends and is recorded."""
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
    subs = [session.declare_subscriber(k, lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes())))
            for k in (keys.robot_state, keys.policy_trace, keys.sim_events)]
    time.sleep(0.5)  # let the subscriptions reach the router
    control = SteeringControl.now("demo", 1, enabled=True, window_start=options.window_start, window_width=options.window_width)
    session.put(keys.policy_control, codec.encode(control))
    command = EpisodeCommand.now("demo", 2, action="start", task="block_bowl", seed=options.seed, max_steps=options.max_steps)
    replies = list(session.get(keys.sim_episode, payload=codec.encode(command), timeout=30.0))
    if not replies or replies[0].err is not None:
        raise RuntimeError(f"the sim did not start the episode: {replies[0].err.payload.to_string() if replies else 'no reply'}")
    started = codec.decode(replies[0].ok.payload.to_bytes(), EpisodeEvent)
    d = started.detail
    report(f"episode {started.episode_id} started: {started.instruction!r}; cameras {d.get('width')}x{d.get('height')}, "
           f"{d.get('execute_steps')} actions a chunk; steering {options.direction} at {options.magnitude} m/s for "
           f"{options.steer_s} s, window b={options.window_start} w={options.window_width}")
    result = DemoResult()
    deadline = time.monotonic() + options.max_steps / CONTROL_HZ * 4 + 120
    models = {keys.robot_state: RobotState, keys.policy_trace: DecodeTrace, keys.sim_events: EpisodeEvent}
    while time.monotonic() < deadline and result.recorded is None:
        try:
            key, payload = inbox.get(timeout=0.5)
        except queue.Empty:
            continue
        try:
            msg = codec.decode(payload, models[key])
        except DecodeError:
            continue
        if isinstance(msg, RobotState) and msg.episode_id == started.episode_id:
            result.states.append(msg)
        elif isinstance(msg, DecodeTrace) and msg.episode_id == started.episode_id:
            result.traces.append(msg)
        elif isinstance(msg, EpisodeEvent) and msg.episode_id == started.episode_id:
            if msg.kind in ("success", "timeout", "stopped", "error") and result.event is None:
                result.event = msg
                report(f"episode ended: {msg.kind} at step {msg.step}")
            elif msg.kind == "recorded":
                result.recorded = Path(str(msg.detail["path"]))
            elif msg.kind in ("hold", "resumed"):
                report(f"sim {msg.kind}: {msg.detail.get('reason', '')}")
    for s in subs:
        s.undeclare()
    return result


def summarise(result: DemoResult, options: DemoOptions, model_line: str) -> dict:
    detail = dict(result.event.detail) if result.event else {}
    steered = [t for t in result.traces if t.forced.any()]
    return {
        "model": model_line,
        "steered_direction": options.direction,
        "block_picked": detail.get("picked_direction"),
        "picked_block_colour": detail.get("picked"),
        "steered_block_picked": detail.get("picked_direction") == options.direction,
        "success": bool(detail.get("success", False)),
        "end": result.event.kind if result.event else "no end event",
        "steps": result.event.step if result.event else None,
        "chunks": detail.get("chunks"),
        "holds": detail.get("holds"),
        "path_efficiency": detail.get("path_efficiency"),
        "steered_chunks": len(steered),
        "tokens_injected": result.forced_tokens,
        "tokens_total": result.total_tokens,
        "median_decode_ms": float(np.median([t.total_ms for t in result.traces])) if result.traces else None,
    }


def save_plot(result: DemoResult, options: DemoOptions, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xy = np.array([s.ee_position[:2] for s in result.states]) if result.states else np.zeros((0, 2))
    fig, ax = plt.subplots(figsize=(5, 5))
    from tokensteer_sim.tasks.blocks import BOWL_CENTRE, BOWL_RADIUS, DIRECTIONS, nominal_block_xy

    bowl = BOWL_CENTRE  # nominal block_bowl layout (the task jitters it by ±2 cm)
    ax.add_patch(plt.Circle(bowl[::-1] * [-1, 1], BOWL_RADIUS, fill=False, color="navy", label="bowl (nominal)"))
    for name in DIRECTIONS:
        p = nominal_block_xy(name)
        ax.scatter(-p[1], p[0], marker="s", s=120, color="tab:orange" if name == options.direction else "grey")
        ax.annotate(name, (-p[1], p[0]), textcoords="offset points", xytext=(6, 6))
    if len(xy):
        ax.plot(-xy[:, 1], xy[:, 0], color="tab:blue", label="tool path")
        ax.scatter(-xy[0, 1], xy[0, 0], color="green", label="start", zorder=3)
        ax.scatter(-xy[-1, 1], xy[-1, 0], color="red", label="end", zorder=3)
    ax.set_xlabel("-y (m, robot's right →)")
    ax.set_ylabel("x (m, forward)")
    ax.set_aspect("equal")
    ax.set_title(f"block_bowl seed {options.seed}: steered {options.direction}")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def save_video(recorded: Path, path: Path) -> int:
    """Exterior-camera frames of the recorded LeRobotDataset as an mp4; returns the frame count."""
    import logging

    import imageio.v3 as iio

    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)  # torchcodec probe noise
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(recorded.name, root=recorded)
    frames = []
    for i in range(len(dataset)):
        image = dataset[i]["observation.images.exterior"]  # C, H, W float in [0, 1]
        frames.append((image.permute(1, 2, 0).numpy() * 255).clip(0, 255).astype(np.uint8))
    if frames:
        iio.imwrite(path, np.stack(frames), fps=15, plugin="pyav", codec="libx264")
    return len(frames)


def run_demo(options: DemoOptions, report: Callable[[str], None] = print) -> dict:
    """Bring the services up, run one steered episode, save the report; returns the summary."""
    from tokensteer_sim.tasks.blocks import DIRECTIONS

    if options.direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {tuple(DIRECTIONS)}")
    options.out_dir.mkdir(parents=True, exist_ok=True)
    policy_env, model_line = policy_environment()
    report(f"policy: {model_line}")
    # --fast: every service on the sim's clock and the sim in lockstep, so the fast episode is the 15 Hz one
    launcher = Launcher(demo_definitions(options, policy_env), namespace=f"demo-{int(time.time())}", report=report,
                        sim_time=not options.real_time)
    try:
        launcher.start()
        with zenoh.open(launcher.client_settings().to_config()) as session:
            result = watch_episode(session, launcher.keys, options, report)
    finally:
        launcher.stop()
    summary = summarise(result, options, model_line)
    (options.out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    save_plot(result, options, options.out_dir / "trajectory.png")
    summary["trajectory_plot"] = str(options.out_dir / "trajectory.png")
    if result.recorded is not None:
        frames = save_video(result.recorded, options.out_dir / "exterior.mp4")
        summary["video"] = f"{options.out_dir / 'exterior.mp4'} ({frames} frames)"
    return summary
