"""`tokensteer steer`: steer the robot yourself, from this terminal, and watch it in rerun.

One command brings everything up — the router and services as `tokensteer up` starts them (the
sim with `interrupt_on_steering`, so a key press acts at once), the live view (`tokensteer
view`: a native window with a display, the web viewer's URL without one) — and starts an episode
of the task. This terminal is the keyboard: arrows/WASD, R/F and space go on to the keyboard
plugin of the intent service (through a FIFO, so this process keeps the terminal and its
status line); `t` toggles token steering, `n` starts the next episode, `q` quits. At the end
a summary of the session is printed and written as JSON.
"""

from __future__ import annotations

import json
import os
import select
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from tokensteer_proto.messages import DecodeTrace, DirectionIntent, EpisodeEvent, RobotState

from .client import (END_KINDS, Deployment, DeploymentError, DeploymentSettings, IntentSetup, PolicySetup, SimSetup,
                     ViewSetup)
from .launcher import state_dir
from .terminal import Terminal, split_keys

HELP = "arrows/WASD move, R up, F down, space release | t: token steering on/off, n: next episode, q: quit"
ENDS = END_KINDS


@dataclass
class SteerOptions:
    task: str = "block_bowl"
    seed: int = 0
    """Seed of the first episode; `n` moves on to the next seed."""
    magnitude: float = 0.5
    """Steering speed of a key press (m/s): the paper's user study used 0.5."""
    window_start: int = 0
    window_width: int = 4
    """Injection window [b, b+w): the user study forced 4 tokens."""
    max_steps: int = 600
    interrupt: bool = True
    """A key press drops the rest of the open-loop chunk (off: wait for the chunk boundary)."""
    viewer: str = "auto"
    """auto, native, web or none (see `tokensteer view`)."""
    grpc_port: int = 9876
    web_port: int = 9090
    view_size: int = 192
    """Side of the camera images shown in the view (the policy itself sees its own size)."""
    out_dir: Path = Path("runs/steer")
    """Where the session summary and each episode's .rrd go."""
    startup_timeout_s: float | None = None
    """None: the one default (`client.default_startup_timeout_s`)."""


@dataclass
class EpisodeTally:
    """What one episode did, for the status line and the summary."""

    episode_id: str
    seed: int
    step: int = 0
    result: str = "running"
    success: bool = False
    chunks: int = 0
    steered_chunks: int = 0
    tokens_injected: int = 0
    tokens_decoded: int = 0
    picked: str | None = None
    key_to_action_ms: list[float] = field(default_factory=list)
    """Each steering key press (start or change of direction) to the first action steered that way."""


def steer_settings(options: SteerOptions, fifo: Path, namespace: str, *, view: bool = True,
                   sim: SimSetup | None = None, policy: PolicySetup | None = None) -> DeploymentSettings:
    """The services as `up` starts them, set for a person at the keyboard (the keyboard plugin
    reading `fifo`), plus the view. `sim` and `policy` add to (replace) the steering session's own."""
    sim = sim or SimSetup()
    policy = policy or PolicySetup()
    return DeploymentSettings(
        intent=IntentSetup(plugins=("keyboard",), plugin_options={"keyboard": {"input": str(fifo)}}, magnitude=options.magnitude),
        policy=PolicySetup(policy=policy.policy, tiny=policy.tiny, window_start=options.window_start,
                           window_width=options.window_width, infer_max_wait_s=policy.infer_max_wait_s),
        sim=SimSetup(interrupt_on_steering=options.interrupt, view_size=options.view_size, policy_spec_timeout_s=5,
                     max_steps=options.max_steps, chunk_timeout_s=sim.chunk_timeout_s),
        view=ViewSetup(viewer=options.viewer, grpc_port=options.grpc_port, web_port=options.web_port,
                       save_dir=options.out_dir / "rrd") if view else None,
        namespace=namespace, startup_timeout_s=options.startup_timeout_s, state_file=state_dir() / "up.json")


class KeyPipe:
    """The FIFO the keyboard plugin reads: opened read-write here first, so the plugin never sees
    end-of-input before this session ends; writes never block (a full pipe drops the keys)."""

    def __init__(self, path: Path) -> None:
        path.unlink(missing_ok=True)
        os.mkfifo(path, 0o600)
        self.path = path
        self.fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)

    def write(self, data: bytes) -> None:
        try:
            os.write(self.fd, data)
        except BlockingIOError:
            pass

    def close(self) -> None:
        os.close(self.fd)
        self.path.unlink(missing_ok=True)


class Session:
    """Episode control, the status line and the tally, driven by what arrives over Zenoh."""

    def __init__(self, deployment: Deployment, options: SteerOptions, say: Callable[[str], None]) -> None:
        self.dep, self.options, self.say = deployment, options, say
        self.stream = deployment.stream(("state", "trace", "events", "intent"))
        self.episodes: list[EpisodeTally] = []
        self.intent: DirectionIntent | None = None
        self.state: RobotState | None = None
        self.trace: DecodeTrace | None = None
        self.steering = True
        self.seed = options.seed
        self._pressed: tuple[float, str] | None = None
        """(when, direction) of the last steering key press not yet seen executed."""
        self._key_at = 0.0
        """When this session last passed a key on to the keyboard plugin (wall clock)."""

    def forward(self, write: Callable[[bytes], None]) -> Callable[[bytes], None]:
        """`write`, noting when each key went on (the start of key press -> steered action)."""
        def send(data: bytes) -> None:
            self._key_at = time.time()
            write(data)
        return send

    @property
    def current(self) -> EpisodeTally | None:
        return self.episodes[-1] if self.episodes else None

    def _send_control(self) -> None:
        o = self.options
        self.dep.set_control(enabled=self.steering, window_start=o.window_start, window_width=o.window_width)

    def start(self) -> None:
        o = self.options
        self._send_control()
        ev = self.dep.start_episode(o.task, self.seed, max_steps=o.max_steps)
        self.episodes.append(EpisodeTally(ev.episode_id, self.seed))
        self.trace = None
        self.say(f"episode {len(self.episodes)}: {o.task} seed {self.seed}: {ev.instruction!r} "
                 f"(cameras {ev.detail.get('width')}x{ev.detail.get('height')}, {ev.detail.get('execute_steps')} actions a chunk)")

    def stop(self) -> None:
        """End the running episode (its reply is its end event)."""
        ep = self.current
        if ep is not None and ep.result == "running":
            self._ended(ep, self.dep.stop_episode())

    def next(self) -> None:
        self.stop()
        self.seed += 1
        self.start()

    def toggle(self) -> None:
        self.steering = not self.steering
        self._send_control()
        self.say(f"token steering {'on' if self.steering else 'off (the policy alone)'}")

    def pump(self) -> None:
        """Handle everything that arrived."""
        for msg in self.stream.drain():
            self._on(msg)

    def _on(self, msg) -> None:
        ep = self.current
        if isinstance(msg, DirectionIntent):
            before = self.intent.direction if self.intent is not None and self.intent.active else None
            self.intent = msg
            now = msg.direction if msg.active else None
            if now is not None and now != before:  # a new press: time it from the key that caused it
                self._pressed = (min(self._key_at, msg.stamp) if self._key_at else msg.stamp, now)
            return
        if ep is None or getattr(msg, "episode_id", None) != ep.episode_id:
            return
        if isinstance(msg, RobotState):
            self.state, ep.step = msg, msg.step
            if self._pressed is not None and msg.steered and msg.direction == self._pressed[1]:
                ep.key_to_action_ms.append((msg.stamp - self._pressed[0]) * 1000.0)
                self._pressed = None
        elif isinstance(msg, DecodeTrace):
            self.trace = msg
            forced = int(msg.forced.sum())
            ep.chunks += 1
            ep.steered_chunks += forced > 0
            ep.tokens_injected += forced
            ep.tokens_decoded += len(msg.ids)
        elif isinstance(msg, EpisodeEvent) and msg.kind in ENDS:
            self._ended(ep, msg)

    def _ended(self, ep: EpisodeTally, msg: EpisodeEvent) -> None:
        if ep.result != "running" or msg.kind not in ENDS:
            return
        ep.result, ep.success, ep.step = msg.kind, bool(msg.detail.get("success", False)), max(ep.step, msg.step)
        ep.picked = msg.detail.get("picked_direction") or msg.detail.get("picked")
        self.say(f"episode {len(self.episodes)} {msg.kind} at step {msg.step}"
                 + (f", picked {ep.picked}" if ep.picked else "") + " — n: next episode, q: quit")

    def status_line(self) -> str:
        ep = self.current
        i = self.intent
        intent = f"{i.direction or 'vector'} {i.magnitude:.2f} m/s" if i is not None and i.active else "none"
        chunk = f"{int(self.trace.forced.sum())}/{len(self.trace.ids)}" if self.trace is not None else "-"
        s = self.state
        tool = f"x{s.ee_position[0]:+.2f} y{s.ee_position[1]:+.2f} z{s.ee_position[2]:+.2f}" if s is not None else "-"
        acting = "steered" if s is not None and s.steered else "free"
        return (f"ep {len(self.episodes)} step {ep.step if ep else 0} | intent {intent} | TS {'on' if self.steering else 'off'} "
                f"({acting}) | chunk tokens forced/decoded {chunk} | tool {tool} | {ep.result if ep else '-'}")

    def summary(self) -> dict:
        rows = [asdict(e) for e in self.episodes]
        lat = sorted(x for e in self.episodes for x in e.key_to_action_ms)
        return {"task": self.options.task, "episodes": rows, "successes": sum(e.success for e in self.episodes),
                "key_to_steered_action_ms": {"n": len(lat), "median": lat[len(lat) // 2] if lat else None}}

    def finish(self) -> None:
        """End a running episode (it counts as stopped) and take in what is still arriving."""
        self.pump()
        try:
            self.stop()
        except DeploymentError as exc:
            self.say(f"[steer] {exc}")
        last = self.stream.get(0.3)  # the last trace comes on the policy's next tick
        if last is not None:
            self._on(last)
        self.pump()
        self.stream.close()


def format_summary(summary: dict) -> str:
    lines = [f"session: {len(summary['episodes'])} episode(s) of {summary['task']}, {summary['successes']} succeeded"]
    for i, e in enumerate(summary["episodes"], 1):
        lines.append(f"  {i}. seed {e['seed']}: {e['result']} at step {e['step']}" + (f", picked {e['picked']}" if e["picked"] else "")
                     + f"; {e['steered_chunks']}/{e['chunks']} chunks steered, {e['tokens_injected']}/{e['tokens_decoded']} tokens injected")
    k = summary["key_to_steered_action_ms"]
    if k["n"]:
        lines.append(f"  key press -> first steered action: median {k['median']:.0f} ms over {k['n']} presses")
    return "\n".join(lines)


def run_steer(options: SteerOptions, stop: threading.Event) -> dict:
    """The interactive session; returns its summary (also written to `out_dir/session.json`)."""
    namespace = f"steer-{uuid.uuid4().hex[:8]}"
    options.out_dir.mkdir(parents=True, exist_ok=True)
    run_dir = state_dir() / "runs" / namespace
    run_dir.mkdir(parents=True, exist_ok=True)
    pipe = KeyPipe(run_dir / "keys.fifo")
    settings = steer_settings(options, pipe.path, namespace)
    session = None
    with Terminal() as term:
        dep = Deployment(settings, report=lambda line: term.say(f"[steer] {line}"), sender="steer")
        term.say(f"[steer] policy: {dep.model}")
        try:
            dep.start()  # `tokensteer status` and `down` find this session (its state file)
            term.say(f"[steer] view: {view_where(options)}")
            session = Session(dep, options, term.say)
            dep.policy_spec()  # the sim follows the spec at each start
            term.say(f"[steer] {HELP}")
            session.start()
            while not stop.is_set():
                ready, _, _ = select.select([term.fd], [], [], 0.1)
                if ready:
                    data = term.read()
                    if not data:
                        break
                    for command in split_keys(data, session.forward(pipe.write)):
                        if command == "quit":
                            stop.set()
                        elif command == "next":
                            session.next()
                        elif command == "toggle":
                            session.toggle()
                session.pump()
                term.status(session.status_line())
            session.finish()
        finally:
            dep.stop()
            if settings.state_file is not None:
                settings.state_file.unlink(missing_ok=True)
            pipe.close()
    summary = session.summary() if session is not None else {"task": options.task, "episodes": [], "successes": 0,
                                                              "key_to_steered_action_ms": {"n": 0, "median": None}}
    (options.out_dir / "session.json").write_text(json.dumps(summary, indent=2))
    return summary


def view_where(options: SteerOptions) -> str:
    """Where the person looks: the web viewer's URL (and the SSH tunnel for it), or a window."""
    from tokensteer_view.hub import ViewerHub
    from tokensteer_view.settings import ViewSettings

    kind = ViewSettings(viewer=options.viewer).resolved_viewer()
    if kind == "none":
        return "none (episodes are still saved as .rrd)"
    if kind == "native":
        return "a rerun window"
    url = ViewerHub("web", grpc_port=options.grpc_port, web_port=options.web_port).web_url
    return (f"open {url} in a browser (over SSH first: ssh -L {options.web_port}:127.0.0.1:{options.web_port} "
            f"-L {options.grpc_port}:127.0.0.1:{options.grpc_port} <this host>)")
