"""`Deployment`: the services started here from typed settings (and stopped after), or joined, and
the requests every entry point makes of them, each with a deadline."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterable
from typing import Any, Literal

import zenoh

from tokensteer_proto import codec
from tokensteer_proto.errors import DecodeError
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import EpisodeCommand, EpisodeEvent, PolicySpec, ServiceHealth, SteeringControl
from tokensteer_proto.settings import ZenohSettings

from ..launcher import Launcher, RunState, client_settings
from .environment import policy_model, service_definitions
from .settings import (COMMAND_TIMEOUT_S, READY_TIMEOUT_S, SERVICES, SPEC_QUERY_TIMEOUT_S, SPEC_TIMEOUT_S,
                       DeploymentSettings, episode_deadline_s)
from .watch import EpisodeStream, EpisodeWatch, watch


class DeploymentError(RuntimeError):
    """The deployment did not answer: a request past its deadline, or an answer that refused."""


def fetch_spec(session: zenoh.Session, keys: Keys, timeout_s: float = SPEC_TIMEOUT_S,
               query_timeout_s: float = SPEC_QUERY_TIMEOUT_S) -> PolicySpec:
    """Ask for the policy's spec until it answers (the policy loads its model first); raises
    DeploymentError after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise DeploymentError(f"no policy answered {keys.policy_spec} within {timeout_s:.0f} s")
        started = time.monotonic()
        for reply in session.get(keys.policy_spec, timeout=min(query_timeout_s, left)):
            if reply.ok is not None:
                try:
                    return codec.decode(reply.ok.payload.to_bytes(), PolicySpec)
                except DecodeError as exc:
                    raise DeploymentError(f"the policy's spec does not decode: {exc}") from exc
        time.sleep(max(0.0, min(0.5, query_timeout_s - (time.monotonic() - started))))  # no busy loop on instant refusals


def episode_command(session: zenoh.Session, keys: Keys, command: EpisodeCommand,
                    timeout_s: float = COMMAND_TIMEOUT_S) -> EpisodeEvent:
    """Send an episode command to the sim; its reply (the `started` event, or a stop's end event).
    Raises DeploymentError when the sim refuses or does not answer within `timeout_s`."""
    for reply in session.get(keys.sim_episode, payload=codec.encode(command), timeout=timeout_s):
        if reply.ok is None:
            raise DeploymentError(f"the sim refused to {command.action}: {reply.err.payload.to_string()}")
        return codec.decode(reply.ok.payload.to_bytes(), EpisodeEvent)
    raise DeploymentError(f"the sim did not answer {command.action} within {timeout_s:.0f} s")


class RobotRequests:
    """The requests about one robot: its steering control, its episodes, its streams (over `keys`,
    the robot's, and `session`)."""

    keys: Keys
    sender: str

    @property
    def session(self) -> zenoh.Session:
        raise NotImplementedError

    def _next(self) -> int:
        raise NotImplementedError

    def set_control(self, enabled: bool = True, window_start: int = 0, window_width: int = 2, **fields: Any) -> SteeringControl:
        """Publish the policy's steering control (on/off, window [b, b+w), rule); returns it."""
        control = SteeringControl(stamp=time.time(), seq=self._next(), sender=self.sender, enabled=enabled,
                                  window_start=window_start, window_width=window_width, **fields)
        self.session.put(self.keys.policy_control, codec.encode(control))
        return control

    def start_episode(self, task: str, seed: int, *, max_steps: int | None = None, instruction: str | None = None,
                      detail: dict[str, Any] | None = None, timeout_s: float = COMMAND_TIMEOUT_S) -> EpisodeEvent:
        """Ask the sim to start an episode; its `started` event. `detail` goes to the episode's
        plugins (the scripted user's plan)."""
        fields: dict[str, Any] = {"task": task, "seed": seed, "max_steps": max_steps, "instruction": instruction}
        if detail is not None:
            fields["detail"] = detail
        command = EpisodeCommand(stamp=time.time(), seq=self._next(), sender=self.sender, action="start",
                                 **{k: v for k, v in fields.items() if v is not None})
        return episode_command(self.session, self.keys, command, timeout_s)

    def stop_episode(self, timeout_s: float = COMMAND_TIMEOUT_S) -> EpisodeEvent:
        """End the running episode; the sim's reply (its end event)."""
        command = EpisodeCommand(stamp=time.time(), seq=self._next(), sender=self.sender, action="stop")
        return episode_command(self.session, self.keys, command, timeout_s)

    def stream(self, topics: Iterable[str] = ("state", "trace", "events")) -> EpisodeStream:
        """A new stream of what the deployment publishes (see `EpisodeStream`); close it after."""
        return EpisodeStream(self.session, self.keys, topics)

    def watch(self, stream: EpisodeStream, started: EpisodeEvent, *, max_steps: int, until_recorded: bool = False,
              on_event: Callable[[EpisodeEvent], None] | None = None, deadline_s: float | None = None) -> EpisodeWatch:
        """Follow `started` on `stream` until it ends (see `watch`); the deadline defaults to
        `episode_deadline_s(max_steps)`."""
        return watch(stream, started, episode_deadline_s(max_steps) if deadline_s is None else deadline_s,
                     until_recorded=until_recorded, on_event=on_event)


class Deployment(RobotRequests):
    """A deployment this process talks to. `start()` (or `with`) starts the router and services
    from `settings` — unless `settings.connect` names a running one to join — and waits until
    every service is ready; `stop()` stops only what it started. Its robot requests
    (`RobotRequests`) are robot 0's; `robot(i)` is robot i's."""

    def __init__(self, settings: DeploymentSettings = DeploymentSettings(), *, report: Callable[[str], None] = print,
                 sender: str = "client") -> None:
        self.settings = settings
        self.report = report
        self.sender = sender
        namespace = settings.namespace or f"{settings.prefix}-{uuid.uuid4().hex[:8]}"
        self.keys = Keys(namespace)
        self.launcher: Launcher | None = None
        """The launcher of the processes started here (None when joined): restarts, logs."""
        self.state: RunState | None = None
        """What `tokensteer status` needs to find a deployment started here."""
        self._session: zenoh.Session | None = None
        self._seq = 0
        _, self.model = policy_model(settings.policy)
        """Which model the policy serves, in words (when started here)."""

    # ----- lifetime ---------------------------------------------------------------------------
    def start(self) -> "Deployment":
        """Start (or join) and wait until ready. Raises LaunchError or DeploymentError, and then
        nothing it started is left running."""
        s = self.settings
        try:
            if s.joined:
                endpoints, zenoh_settings = list(s.connect or ()), ZenohSettings(mode="client", connect=list(s.connect or ()))
            else:
                self.launcher = Launcher(service_definitions(s), namespace=self.keys.namespace,
                                         startup_timeout_s=s.startup_deadline_s, report=self.report,
                                         sim_time=s.sim_time, state_file=s.state_file)
                self.state = self.launcher.start()
                endpoints = self.launcher.router_endpoints
                zenoh_settings = client_settings(endpoints)
            self._session = zenoh.open(zenoh_settings.to_config())
            self.router_endpoints = endpoints
            if s.joined:  # processes named by whoever started them: one ready process of each service
                self.wait_ready(s.services)
            else:
                self.wait_ready(s.instances, by="instance")
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> dict[str, int | None]:
        """Close the session; stop what was started here. Returns the exit codes (none when joined)."""
        if self._session is not None:
            self._session.close()
            self._session = None
        codes: dict[str, int | None] = {}
        if self.launcher is not None:
            codes = self.launcher.stop()
        return codes

    def __enter__(self) -> "Deployment":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def session(self) -> zenoh.Session:
        """This client's Zenoh session (open between start and stop)."""
        if self._session is None:
            raise DeploymentError("the deployment is not started")
        return self._session

    def _next(self) -> int:
        self._seq += 1
        return self._seq

    def robot(self, robot: int | str = 0) -> Robot:
        """Robot `robot`'s requests (its keys), on this deployment's session."""
        return Robot(self, str(robot))

    @property
    def robots(self) -> list[Robot]:
        """Every robot this deployment was started (or joined) with."""
        return [self.robot(i) for i in range(self.settings.robots)]

    # ----- requests ---------------------------------------------------------------------------
    def wait_ready(self, services: Iterable[str] = SERVICES, timeout_s: float = READY_TIMEOUT_S,
                   by: Literal["service", "instance"] = "service") -> None:
        """Until every one of `services` says `ok` in its heartbeat (kinematics: it has the
        policy's spec), so the first episode runs like the others. `by="instance"`: the names are
        processes (`sim`, `sim-1`, ... as the launcher names them); `"service"`: some process of
        that service (a deployment started elsewhere names its processes its own way). Raises
        DeploymentError naming those that are not."""
        wanted = tuple(services)
        states: dict[str, str] = {}

        def note(sample: zenoh.Sample) -> None:
            try:
                health = codec.decode(sample.payload.to_bytes(), ServiceHealth)
            except DecodeError:
                return
            name = health.instance if by == "instance" else health.service
            if by == "instance" or states.get(name) != "ok":  # one ok process of a service is enough
                states[name] = health.state

        sub = self.session.declare_subscriber(self.keys.health(), note)
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if all(states.get(n) == "ok" for n in wanted):
                    return
                time.sleep(0.1)
        finally:
            sub.undeclare()
        raise DeploymentError(f"services not ready after {timeout_s:.0f} s: "
                              + ", ".join(f"{n}={states.get(n, 'silent')}" for n in wanted if states.get(n) != "ok"))

    def counters(self, service: str) -> "HeartbeatCounters":
        """The newest counters `service`'s heartbeats carry, kept up to date until closed."""
        return HeartbeatCounters(self.session, self.keys, service)

    def policy_spec(self, timeout_s: float = SPEC_TIMEOUT_S) -> PolicySpec:
        """The policy's spec (horizon, normalisation, tokenizer, execute steps, image size)."""
        return fetch_spec(self.session, self.keys, timeout_s)

class Robot(RobotRequests):
    """One robot of a deployment (`Deployment.robot(i)`), sharing its session."""

    def __init__(self, deployment: "Deployment", robot: str) -> None:
        self.deployment = deployment
        self.keys = deployment.keys.for_robot(robot)
        self.sender = deployment.sender

    @property
    def robot(self) -> str:
        return self.keys.robot

    @property
    def session(self) -> zenoh.Session:
        return self.deployment.session

    def _next(self) -> int:
        return self.deployment._next()


class HeartbeatCounters:
    """A service's counters as its last heartbeat said (`latest()`), followed until `close()`."""

    def __init__(self, session: zenoh.Session, keys: Keys, service: str) -> None:
        self._lock = threading.Lock()
        self._latest: dict[str, int] = {}
        self._sub = session.declare_subscriber(keys.health(service), self._note)

    def _note(self, sample: zenoh.Sample) -> None:
        try:
            health = codec.decode(sample.payload.to_bytes(), ServiceHealth)
        except DecodeError:
            return
        with self._lock:
            self._latest = dict(health.counters)

    def latest(self) -> dict[str, int]:
        with self._lock:
            return dict(self._latest)

    def close(self) -> None:
        self._sub.undeclare()
