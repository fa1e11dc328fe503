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
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from tokensteer_policy.policy_dir import PolicyDir
from tokensteer_proto.messages import EpisodeEvent

from .client import Deployment, DeploymentSettings, EpisodeWatch, IntentSetup, PolicySetup, SimSetup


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
    policy: Path | None = None
    """Policy directory to serve (e.g. one `tokensteer convert openpi` wrote); None: the embedded policy."""


def demo_settings(options: DemoOptions, policy: PolicySetup | None = None, sim: SimSetup | None = None) -> DeploymentSettings:
    """The deployment `tokensteer up` starts, set for the demo: the scripted user steers the first
    `steer_s` seconds, the sim records; --fast puts every service on the sim's clock and the sim in
    lockstep, so the fast episode is the 15 Hz one. `policy` and `sim` replace the demo's own."""
    intent = IntentSetup(plugins=("scripted",), magnitude=options.magnitude,
                         plugin_options={"scripted": {"script": f"{options.steer_s} {options.direction}", "on_episode": True}})
    policy = policy or PolicySetup()
    policy = PolicySetup(policy=policy.policy, tiny=policy.tiny, window_start=options.window_start,
                         window_width=options.window_width, execute_steps=policy.execute_steps, sampling=policy.sampling,
                         infer_max_wait_s=policy.infer_max_wait_s)
    sim = sim or SimSetup(record_root=options.out_dir / "recordings", real_time=options.real_time,
                          execute_steps=options.execute_steps)
    return DeploymentSettings(intent=intent, policy=policy, sim=sim, sim_time=not options.real_time,
                              namespace=f"demo-{int(time.time())}")


def watch_episode(dep: Deployment, options: DemoOptions, report: Callable[[str], None]) -> EpisodeWatch:
    """Start the episode and collect states, traces and events until it ends and is recorded."""
    with dep.stream() as stream:
        dep.set_control(enabled=True, window_start=options.window_start, window_width=options.window_width)
        started = dep.start_episode("block_bowl", options.seed, max_steps=options.max_steps)
        d = started.detail
        report(f"episode {started.episode_id} started: {started.instruction!r}; cameras {d.get('width')}x{d.get('height')}, "
               f"{d.get('execute_steps')} actions a chunk; steering {options.direction} at {options.magnitude} m/s for "
               f"{options.steer_s} s, window b={options.window_start} w={options.window_width}")

        def said(event: EpisodeEvent) -> None:
            if event.kind in ("success", "timeout", "stopped", "error"):
                report(f"episode ended: {event.kind} at step {event.step}")
            elif event.kind in ("hold", "resumed"):
                report(f"sim {event.kind}: {event.detail.get('reason', '')}")

        return dep.watch(stream, started, max_steps=options.max_steps, until_recorded=True, on_event=said)


def summarise(result: EpisodeWatch, options: DemoOptions, model_line: str) -> dict:
    detail = dict(result.end.detail) if result.end else {}
    steered = [t for t in result.traces if t.forced.any()]
    return {
        "model": model_line,
        "steered_direction": options.direction,
        "block_picked": detail.get("picked_direction"),
        "picked_block_colour": detail.get("picked"),
        "steered_block_picked": detail.get("picked_direction") == options.direction,
        "success": bool(detail.get("success", False)),
        "end": result.end.kind if result.end else "no end event",
        "steps": result.end.step if result.end else None,
        "chunks": detail.get("chunks"),
        "holds": detail.get("holds"),
        "path_efficiency": detail.get("path_efficiency"),
        "steered_chunks": len(steered),
        "tokens_injected": result.forced_tokens,
        "tokens_total": result.total_tokens,
        "median_decode_ms": float(np.median([t.total_ms for t in result.traces])) if result.traces else None,
    }


def save_plot(result: EpisodeWatch, options: DemoOptions, path: Path) -> None:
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
    setup = None if options.policy is None else PolicySetup(policy=PolicyDir(options.policy))
    dep = Deployment(demo_settings(options, policy=setup), report=report, sender="demo")
    report(f"policy: {dep.model}")
    with dep:
        result = watch_episode(dep, options, report)
    summary = summarise(result, options, dep.model)
    (options.out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    save_plot(result, options, options.out_dir / "trajectory.png")
    summary["trajectory_plot"] = str(options.out_dir / "trajectory.png")
    if result.recorded is not None:
        frames = save_video(result.recorded, options.out_dir / "exterior.mp4")
        summary["video"] = f"{options.out_dir / 'exterior.mp4'} ({frames} frames)"
    return summary
