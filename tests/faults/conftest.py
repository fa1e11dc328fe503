"""The fault suite's deployment: the four real services as OS processes around the Python router,
started and supervised by tokensteer's own Launcher (what `tokensteer up` runs), plus an observer
Zenoh session that records what crosses the network.

The intent service runs the scripted plugin in a loop (steer left for 1.5 s, rest 0.5 s, 50 Hz),
the policy is the embedded one, and the sim runs at 15 Hz wall clock — the whole loop, as a
user has it.
"""

from __future__ import annotations

import bisect
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tokensteer.client import DeploymentSettings, IntentSetup, PolicySetup, SimSetup, service_definitions
from tokensteer.launcher import Launcher
from tokensteer_proto import codec
from tokensteer_proto.errors import DecodeError
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import (DecodeTrace, DirectionIntent, EpisodeCommand, EpisodeEvent, Message, RobotState,
                                      ServiceHealth, SteeringTokens)
from tokensteer_proto.settings import ZenohSettings
from tokensteer_proto.testing import LAG_S, free_port, unique_namespace, wait_until

REPO = Path(__file__).resolve().parents[2]
PERIOD = 1.0 / 15.0
CHUNK_TIMEOUT_S = float(os.environ.get("TOKENSTEER_FAULTS_CHUNK_TIMEOUT_S", 2.0))
"""The sim's chunk deadline in the fault suite (the service's default is 0.5 s). Longer here so that
the loop runs at all on a loaded 2-core machine, where one decode took 1-1.6 s: the faults are under
test, not the decode time. The policy decodes a query that waited up to this long for its turn
(its infer_max_wait_s, 0.3 s by default, would refuse nearly all of them there)."""
STEERING_TTL_S = 0.3
"""Kinematics' token time-to-live (its default)."""
INTENT_HOLD_S = 1.0
"""Kinematics drops an intent not refreshed for this long (its default)."""
WAIT_S = LAG_S
"""How long a test waits for something that takes a second on an idle machine (an event, steering
coming back): a deadline for a hang, not a timing check."""

SCRIPT = "1.5 left, 0.5 rest"
"""The suite's user: left for 1.5 s, a rest, again (the hostile-direction checks rely on one direction)."""
PERSON_SCRIPT = ("0.8 left, 0.4 rest, 1.6 forward, 1.0 rest, 0.3 left, 0.5 right, 0.6 rest, 2.4 back, 1.8 rest, "
                 "0.5 forward, 0.2 rest, 0.5 forward, 3.0 rest, 1.2 right, 0.4 left, 0.8 rest")
"""A person at the keys (the long soak's user): bursts short and long, releases, a direction changed
without a release, a double tap, long rests — 17 s, looped."""


def settings(record_root: Path | None = None, chunk_timeout_s: float = CHUNK_TIMEOUT_S, script: str = SCRIPT) -> DeploymentSettings:
    """compose.yaml's services with the fault suite's settings: the scripted user steering in a
    loop, the embedded policy, the sim at 15 Hz wall clock (recording under `record_root`, if given)."""
    return DeploymentSettings(
        intent=IntentSetup(plugins=("scripted",), plugin_options={"scripted": {"script": script, "loop": True,
                                                                                "rate_hz": 50}}),
        policy=PolicySetup(infer_max_wait_s=chunk_timeout_s),
        sim=SimSetup(real_time=True, chunk_timeout_s=chunk_timeout_s, policy_spec_timeout_s=5, record_root=record_root))


class Recorder:
    """Decodes everything one key carries into a list (Zenoh callbacks only append)."""

    def __init__(self, session: zenoh.Session, key: str, model: type[Message]) -> None:
        self.items: list[tuple[float, Message]] = []
        self.rejected = 0

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                self.items.append((time.time(), codec.decode(sample.payload.to_bytes(), model)))
            except DecodeError:
                self.rejected += 1

        self._sub = session.declare_subscriber(key, on_sample)

    def since(self, t: float) -> list[Message]:
        return [m for at, m in list(self.items) if at >= t]

    def close(self) -> None:
        self._sub.undeclare()


class ImpairedLink:
    """`python -m tokensteer.impair` between the services and the router (a process of its own):
    `set("delay 20 5")` changes the link, every service's traffic crosses it."""

    def __init__(self) -> None:
        self.router_port, port = free_port(), free_port()
        self._proc = subprocess.Popen([sys.executable, "-m", "tokensteer.impair", str(port), str(self.router_port)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.endpoint = json.loads(self._proc.stdout.readline())["listening"]

    def set(self, command: str) -> dict:
        self._proc.stdin.write(command + "\n")
        self._proc.stdin.flush()
        reply = json.loads(self._proc.stdout.readline())
        assert "error" not in reply, reply
        return reply

    def close(self) -> None:
        self._proc.stdin.close()  # the relay ends with its stdin
        self._proc.wait(timeout=10)


class Deployment:
    """A running deployment and what it said."""

    def __init__(self, state_dir: Path, *, record: bool = False, link: ImpairedLink | None = None,
                 chunk_timeout_s: float = CHUNK_TIMEOUT_S, script: str = SCRIPT) -> None:
        self.lines: list[str] = []
        os.environ["TOKENSTEER_STATE_DIR"] = str(state_dir)  # the launcher's log directory
        self.record_root = state_dir / "episodes"
        # recording: the sim imports LeRobot's dataset writer, minutes more to start on a loaded machine
        definitions = service_definitions(settings(self.record_root if record else None, chunk_timeout_s, script), REPO / "compose.yaml")
        routed = {} if link is None else {"router_listen": f"tcp/127.0.0.1:{link.router_port}", "services_connect": [link.endpoint]}
        zenohd = os.environ.get("TOKENSTEER_ZENOHD")  # the suite over zenohd instead of the Python router
        self.launcher = Launcher(definitions, namespace=unique_namespace("faults"), report=self._report,
                                 zenohd=Path(zenohd) if zenohd else None, **routed)
        self.keys: Keys = self.launcher.keys
        self.launcher.start()
        self._stop = threading.Event()
        self._supervisor = threading.Thread(target=self.launcher.supervise, args=(self._stop,), daemon=True)
        self._supervisor.start()
        self.session = zenoh.open(ZenohSettings(mode="client", connect=self.launcher.router_endpoints).to_config())
        self.states = Recorder(self.session, self.keys.robot_state, RobotState)
        self.events = Recorder(self.session, self.keys.sim_events, EpisodeEvent)
        self.traces = Recorder(self.session, self.keys.policy_trace, DecodeTrace)
        self.tokens = Recorder(self.session, self.keys.steering_tokens, SteeringTokens)
        self.intents = Recorder(self.session, self.keys.intent_direction, DirectionIntent)
        self.health = Recorder(self.session, self.keys.health(), ServiceHealth)
        self._recorders = [self.states, self.events, self.traces, self.tokens, self.intents, self.health]

    def _report(self, line: str) -> None:
        self.lines.append(f"{time.time():.3f} {line}")

    # ----- processes --------------------------------------------------------------------------
    def pid(self, name: str) -> int:
        return self.launcher.processes[name].pid

    def running(self, name: str) -> bool:
        return self.launcher.processes[name].poll() is None

    def restart(self, name: str):
        """Restart through the launcher's request path (the one `tokensteer restart` uses); the
        launcher's own start deadline bounds it."""
        return self.launcher.request_restart(name).result(timeout=self.launcher.startup_timeout_s + 60)

    def wait_line(self, pattern: str, after: float, timeout_s: float) -> float:
        """When the launcher reported a line containing `pattern` (at or after `after`)."""
        def reported() -> float | None:
            for line in list(self.lines):
                at, text = line.split(" ", 1)
                if float(at) >= after and pattern in text:
                    return float(at)
            return None

        return wait_until(reported, timeout_s, lambda: f"launcher never reported {pattern!r}; it said:\n" + "\n".join(self.lines))

    # ----- episodes ---------------------------------------------------------------------------
    def command(self, timeout_s: float = 60.0, **fields) -> EpisodeEvent:
        cmd = EpisodeCommand.now("faults", int(time.time() * 1000), **fields)
        replies = list(self.session.get(self.keys.sim_episode, payload=codec.encode(cmd), timeout=timeout_s))
        assert replies, "the sim did not answer"
        assert replies[0].ok is not None, replies[0].err.payload.to_string()
        return codec.decode(replies[0].ok.payload.to_bytes(), EpisodeEvent)

    def start_episode(self, seed: int = 0) -> EpisodeEvent:
        """Start an episode and return once the arm executes the policy's chunks."""
        started = self.command(action="start", task="block_bowl", seed=seed, max_steps=100_000)
        self.wait_moving(started.episode_id)
        return started

    def wait_moving(self, episode_id: str) -> float:
        """Until a step of `episode_id` executes a chunk's action (not a hold); its stamp."""
        moving: list[float] = []
        self.wait_for(lambda: moving.extend(s.stamp for s in self.states.since(0) if s.episode_id == episode_id and not s.holding)
                      or moving, WAIT_S, f"{episode_id} never executed a chunk (see {self.launcher.log_dir}/sim.log)")
        return max(moving)

    def restore(self) -> None:
        """Bring the deployment back after a test, whatever it did: thaw every process, restart
        any that is gone, so that one failure does not fail the tests after it."""
        services = [n for n in self.launcher.processes if n != "router"]
        for name in services:
            if self.running(name):
                os.kill(self.pid(name), signal.SIGCONT)
        for name in services:
            if not self.running(name):
                self.lines.append(f"{time.time():.3f} [restore] restarting {name}")
                self.restart(name)

    def event(self, episode_id: str, kind: str, after: float, timeout_s: float) -> EpisodeEvent:
        found: list[EpisodeEvent] = []
        self.wait_for(lambda: found.extend(e for e in self.events.since(after) if e.episode_id == episode_id and e.kind == kind) or found,
                      timeout_s, f"no {kind} event for {episode_id}: {[e.kind for e in self.events.since(after)]}")
        return found[0]

    def counters(self, service: str, after: float, timeout_s: float = WAIT_S) -> dict[str, int]:
        """The counters of `service`'s first heartbeat sent after `after`."""
        beats: list[ServiceHealth] = []
        try:
            self.wait_for(lambda: beats.extend(h for h in self.health.since(after) if h.service == service and h.stamp > after) or beats,
                          timeout_s, f"no heartbeat from {service} (its stacks are in {self.launcher.log_dir}/{service}.log)")
        except AssertionError:
            if self.running(service):
                os.kill(self.pid(service), signal.SIGUSR1)  # faulthandler: every thread's stack into its log
            raise
        return beats[0].counters

    def counters_until(self, service: str, done: Callable[[dict[str, int]], bool], after: float,
                       timeout_s: float = WAIT_S) -> dict[str, int]:
        """The counters of the first heartbeat of `service` sent after `after` for which
        `done(counters)` holds (a flood's backlog is still being worked through before it)."""
        found: list[dict[str, int]] = []
        self.wait_for(lambda: found.extend(h.counters for h in self.health.since(after)
                                           if h.service == service and h.stamp > after and done(h.counters)) or found,
                      timeout_s, f"{service}'s counters never got there: {self.counters(service, after)}")
        return found[0]

    @staticmethod
    def wait_for(cond: Callable[[], object], timeout_s: float, message: str) -> None:
        wait_until(cond, timeout_s, message)

    def close(self) -> dict[str, int | None]:
        try:
            self.command(action="stop", timeout_s=10)
        except AssertionError:
            pass
        for r in self._recorders:
            r.close()
        self.session.close()
        self._stop.set()
        self._supervisor.join(timeout=30)
        return self.launcher.stop()


def _deployment(state_dir: Path, **options) -> Iterator[Deployment]:
    previous = os.environ.get("TOKENSTEER_STATE_DIR")
    d = Deployment(state_dir, **options)
    try:
        yield d
    finally:
        codes = d.close()
        if previous is None:
            os.environ.pop("TOKENSTEER_STATE_DIR", None)
        else:
            os.environ["TOKENSTEER_STATE_DIR"] = previous
        print("launcher said:\n" + "\n".join(d.lines))
        print("exit codes:", codes)


@pytest.fixture(scope="session")
def deployment(tmp_path_factory) -> Iterator[Deployment]:
    """One deployment for the whole fault suite (starting torch, LeRobot and MuJoCo takes a while);
    each test leaves it running, whatever it killed restarted."""
    yield from _deployment(tmp_path_factory.mktemp("state"))


@pytest.fixture(autouse=True)
def _restored(request) -> Iterator[None]:
    """After each test that used a deployment: everything thawed and running again."""
    yield
    for name in ("deployment", "recording_deployment"):
        if name in request.fixturenames:
            request.getfixturevalue(name).restore()


@pytest.fixture(scope="module")
def recording_deployment(tmp_path_factory) -> Iterator[Deployment]:
    """The same with the sim recording every episode as a LeRobotDataset."""
    yield from _deployment(tmp_path_factory.mktemp("state-rec"), record=True)


def presses(intents: list[DirectionIntent]) -> list[DirectionIntent]:
    """The intent service's presses: an active intent after an inactive one (or the first), or one
    whose direction changed, oldest first."""
    out: list[DirectionIntent] = []
    last: DirectionIntent | None = None
    for m in sorted(intents, key=lambda m: m.stamp):
        if m.active and (last is None or not last.active or last.direction != m.direction):
            out.append(m)
        last = m
    return out


def key_to_action_ms(intents: list[DirectionIntent], states: list[RobotState]) -> list[tuple[float, float | None]]:
    """(press stamp, ms to the first control step steered its way — None if none came before the
    next press) for every press."""
    marks = presses(intents)
    ordered = sorted(states, key=lambda s: s.stamp)
    stamps = [s.stamp for s in ordered]
    out: list[tuple[float, float | None]] = []
    for m, nxt in zip(marks, [*marks[1:], None]):
        until = nxt.stamp if nxt is not None else float("inf")
        after = ordered[bisect.bisect_left(stamps, m.stamp):bisect.bisect_left(stamps, until)]  # the steps before the next press
        act = next((s.stamp for s in after if s.steered and s.direction == m.direction), None)
        out.append((m.stamp, None if act is None else (act - m.stamp) * 1e3))
    return out


def p50_p95(values: np.ndarray) -> list[float] | None:
    """[p50, p95] rounded to 0.1, None for no values: how the suite's rows report a latency."""
    return [round(float(np.percentile(values, q)), 1) for q in (50, 95)] if values.size else None


class Measurements:
    """What the fault tests measured, one row per fault: printed at the end of the session and,
    with TOKENSTEER_FAULTS_REPORT=<file.json>, written there (the table in docs/faults.md)."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def add(self, fault: str, expected: str, **measured: object) -> None:
        row = {"fault": fault, "expected": expected, **measured}
        self.rows.append(row)
        print(f"[faults] {row}")


@pytest.fixture(scope="session")
def measured() -> Iterator[Measurements]:
    import json

    m = Measurements()
    yield m
    out = os.environ.get("TOKENSTEER_FAULTS_REPORT")
    if out:
        previous = json.loads(Path(out).read_text()) if Path(out).is_file() else []
        Path(out).write_text(json.dumps(previous + m.rows, indent=2))
