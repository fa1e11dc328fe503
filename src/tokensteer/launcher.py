"""`tokensteer up`: every service as its own OS process around a private loopback router.

The launcher starts a Python Zenoh router on 127.0.0.1 (port chosen by the OS unless given),
starts each service from its compose definition as a Zenoh client of that router in a fresh
namespace, waits for each liveliness token, then supervises: a process that exits or loses its
liveliness is reported. Stopping (Ctrl-C, SIGTERM, `tokensteer down`) terminates every child and
reports exit codes. Children also get SIGTERM from the kernel if the launcher itself dies.
A service (or the router) is restarted on request: `restart()` here, or a LauncherCommand query
on `keys.launcher` (`tokensteer restart <service>`), handled by the supervising loop.
"""

from __future__ import annotations

import ctypes
import json
from concurrent.futures import Future
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any
from dataclasses import asdict, dataclass, field
from pathlib import Path

import zenoh

from tokensteer_proto import codec
from tokensteer_proto.errors import DecodeError
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import LauncherCommand, LauncherEvent
from tokensteer_proto.settings import ZenohSettings
from tokensteer_proto.settings import startup_timeout_s as default_startup_timeout_s
from tokensteer_proto.testing import free_port

from .definitions import ServiceDefinition
from .secure import OPERATOR, Profile

_PR_SET_PDEATHSIG = 1


class LaunchError(RuntimeError):
    """A service did not come up: it exited, or its liveliness did not appear in time."""


def state_dir() -> Path:
    """Where `up` writes its state file and service logs (`TOKENSTEER_STATE_DIR` overrides)."""
    default = Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state")) / "tokensteer"
    return Path(os.environ.get("TOKENSTEER_STATE_DIR", default))


@dataclass
class RunState:
    """What `down` and `status` need to find a running deployment."""

    namespace: str
    router: list[str]
    launcher_pid: int
    pids: dict[str, int] = field(default_factory=dict)
    """Service name -> pid, plus `router`."""
    log_dir: str = ""
    secure_dir: str = ""
    """The secured profile's directory (`up --secure`), else empty."""

    def zenoh_settings(self) -> ZenohSettings:
        """How the operator's tools join this deployment (logged in as the operator when secured)."""
        if self.secure_dir:
            return Profile.load(Path(self.secure_dir)).client_settings(OPERATOR, self.router)
        return client_settings(self.router)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(asdict(self), indent=2))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> "RunState":
        return cls(**json.loads(path.read_text()))


def _die_with_parent() -> None:
    """In the child before exec: get SIGTERM when the launcher dies, so nothing is orphaned."""
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _describe_exit(code: int | None) -> str:
    if code is None:
        return "running"
    if code < 0:
        return f"killed by {signal.Signals(-code).name}"
    return f"exited with code {code}"


def _last_line(log: Path) -> str:
    """The last non-empty line a service wrote (its reason for exiting, when it gives one)."""
    try:
        lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return "(no log)"
    return lines[-1][:500] if lines else "(empty log)"


def _accepts(host: str, port: int) -> bool:
    """Does something accept TCP connections on host:port?"""
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def client_settings(router: list[str]) -> ZenohSettings:
    return ZenohSettings(mode="client", connect=router)


class Launcher:
    """Starts, watches and stops one local deployment."""

    def __init__(
        self,
        definitions: list[ServiceDefinition],
        *,
        namespace: str,
        router_listen: str = "tcp/127.0.0.1:0",
        startup_timeout_s: float | None = None,
        report: Callable[[str], None] = print,
        interactive: frozenset[str] = frozenset(),
        sim_time: bool = False,
        state_file: Path | None = None,
        secure: Profile | None = None,
        services_connect: list[str] | None = None,
        zenohd: Path | None = None,
    ) -> None:
        if zenohd is not None and secure is not None:
            raise LaunchError("the secured profile configures the Python router only; run zenohd without --secure")
        self.definitions = definitions
        self.zenohd = zenohd
        """Run this `zenohd` binary as the router (on `router_listen`'s port, a free one if 0)
        instead of the Python router; restarted on the same port like it."""
        self.services_connect = services_connect
        """The services connect here instead of to the router (a relay between them and it, e.g.
        `python -m tokensteer.impair`); the launcher's own session connects to the router."""
        self.interactive = interactive
        """Services that share the launcher's terminal (the keyboard plugin reads /dev/tty)."""
        self.sim_time = sim_time
        """Every service on the sim's clock and the sim in lockstep (a fast run that means the same
        as a real-time one: `TOKENSTEER_USE_SIM_TIME`, `TOKENSTEER_LOCKSTEP`)."""
        self.keys = Keys(namespace)
        self.router_listen = router_listen
        self.startup_timeout_s = startup_timeout_s if startup_timeout_s is not None else default_startup_timeout_s()
        """Per start and per restart (None: `TOKENSTEER_STARTUP_TIMEOUT_S`, default 300 s)."""
        self.report = report
        self.state_file = state_file
        """Where the RunState is written once everything is alive, and again after each restart."""
        self.secure = secure
        """With a profile: the router authenticates every session, enforces its ACL and speaks TLS only."""
        self.log_dir = state_dir() / "runs" / namespace
        self.router_endpoints: list[str] = []
        self._router: subprocess.Popen[str] | None = None
        self._procs: dict[str, subprocess.Popen[bytes]] = {}
        self._exited: set[str] = set()
        self._stopped: dict[str, int | None] | None = None
        self._session: zenoh.Session | None = None
        self._alive_events: queue.Queue[tuple[str, bool]] = queue.Queue()
        self._liveliness: object | None = None
        self._health: object | None = None
        self._last_beat: dict[str, float] = {}
        self._silent: set[str] = set()
        self._requests: queue.Queue[zenoh.Query | tuple[str, Future]] = queue.Queue(maxsize=16)
        self._control: object | None = None
        self._seq = 0
        self.rejected = 0
        """Malformed requests on `keys.launcher`, answered with an error and otherwise ignored."""
        self.alive: set[str] = set()
        """Instances with a liveliness token (the launcher names each after its definition: `sim`, `sim-1`)."""

    # ----- start ----------------------------------------------------------------------------
    def start(self) -> RunState:
        """Start router and services; return once every service is alive. Raises LaunchError, and
        then nothing it started is left running (a caller that only catches the error must not be
        left with live processes and a Zenoh session that keep its interpreter from exiting)."""
        try:
            return self._start()
        except BaseException:
            self.stop()
            raise

    def _start(self) -> RunState:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._start_router()
        self._session = zenoh.open(self.client_settings().to_config())
        self._liveliness = self._session.liveliness().declare_subscriber(
            self.keys.alive(), lambda s: self._alive_events.put((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)), history=True
        )
        # Liveliness only says a session is connected; the heartbeat says the service loop runs.
        self._health = self._session.declare_subscriber(
            self.keys.health(), lambda s: self._last_beat.__setitem__(str(s.key_expr).split("/")[-1], time.monotonic())
        )
        self._control = self._session.declare_queryable(self.keys.launcher, self._enqueue_request)
        started = time.monotonic()
        for definition in self.definitions:
            self._start_service(definition)
        self._wait_alive(started)
        self.report(f"all {len(self.definitions)} services alive in {time.monotonic() - started:.1f} s "
                    f"(namespace {self.keys.namespace}, router {', '.join(self.router_endpoints)}, logs {self.log_dir})")
        return self._save_state()

    def client_settings(self) -> ZenohSettings:
        """How the launcher (and tools acting for the operator) join the router."""
        if self.secure is not None:
            return self.secure.client_settings(OPERATOR, self.router_endpoints)
        return client_settings(self.router_endpoints)

    @property
    def processes(self) -> dict[str, subprocess.Popen]:
        """Every process started so far by name, the router as `router` (running or exited)."""
        procs: dict[str, subprocess.Popen] = dict(self._procs)
        if self._router is not None:
            procs["router"] = self._router
        return procs

    @property
    def connected(self) -> bool:
        """The launcher's own Zenoh session is open (between a start and its stop)."""
        return self._session is not None

    def _save_state(self) -> RunState:
        pids = {n: p.pid for n, p in self._procs.items()} | {"router": self._router.pid}
        state = RunState(self.keys.namespace, self.router_endpoints, os.getpid(), pids, str(self.log_dir),
                         str(self.secure.directory) if self.secure else "")
        if self.state_file is not None:
            state.save(self.state_file)
        return state

    def _start_router(self) -> None:
        log = open(self.log_dir / "router.log", "a")
        listen = self.router_endpoints[0] if self.router_endpoints else self.router_listen  # a restart keeps the port
        if self.zenohd is not None:
            self._start_zenohd(listen, log)
            return
        env = {**os.environ, **(self.secure.router_env() if self.secure else {})}
        self._router = subprocess.Popen(
            [sys.executable, "-m", "tokensteer.router", listen], env=env,
            stdout=subprocess.PIPE, stderr=log, text=True, preexec_fn=_die_with_parent, start_new_session=True,
        )
        line = self._router.stdout.readline() if self._router.stdout else ""
        try:
            self.router_endpoints = json.loads(line)["listen"]
        except (ValueError, KeyError) as exc:
            raise LaunchError(f"router did not start ({_describe_exit(self._router.poll())}); see {self.log_dir / 'router.log'}") from exc
        self.report(f"router listening on {', '.join(self.router_endpoints)}")

    def _start_zenohd(self, listen: str, log: Any) -> None:
        """zenohd on 127.0.0.1: it prints no endpoint line, so the port is chosen here (if 0) and the
        router is up once it accepts a TCP connection."""
        host, _, port = listen.rpartition(":")
        if not host.startswith("tcp/"):
            raise LaunchError(f"zenohd listens on tcp/HOST:PORT here, not {listen!r}")
        port = port if port != "0" else str(free_port())
        listen = f"{host}:{port}"
        self._router = subprocess.Popen(
            [str(self.zenohd), "--no-multicast-scouting", "-l", listen], stdout=log, stderr=log, text=True,
            preexec_fn=_die_with_parent, start_new_session=True)
        deadline = time.monotonic() + 30.0
        while not _accepts(host.removeprefix("tcp/"), int(port)):
            if self._router.poll() is not None or time.monotonic() > deadline:
                raise LaunchError(f"zenohd did not start ({_describe_exit(self._router.poll())}); see {self.log_dir / 'router.log'}")
            time.sleep(0.05)
        self.router_endpoints = [listen]
        self.report(f"router (zenohd) listening on {listen}")

    def _environment(self, definition: ServiceDefinition) -> dict[str, str]:
        env = {**os.environ, **definition.environment}
        env.update({
            "TOKENSTEER_NAMESPACE": self.keys.namespace,
            "TOKENSTEER_INSTANCE": definition.name,
            "TOKENSTEER_ZENOH__MODE": "client",
            "TOKENSTEER_ZENOH__CONNECT": json.dumps(self.services_connect or self.router_endpoints),
            "PYTHONUNBUFFERED": "1",
        })
        if self.sim_time:
            env.update({"TOKENSTEER_USE_SIM_TIME": "true", "TOKENSTEER_LOCKSTEP": "true"})
        if self.secure is not None:
            env.update(self.secure.client_env(definition.name))
        return env

    def _start_service(self, definition: ServiceDefinition) -> None:
        command = [sys.executable if part == "python" else part for part in definition.command]
        log = open(self.log_dir / f"{definition.name}.log", "ab")  # a restart appends: the old run's last words stay
        interactive = definition.name in self.interactive
        self._procs[definition.name] = subprocess.Popen(
            command, env=self._environment(definition), stdout=log, stderr=subprocess.STDOUT,
            stdin=None if interactive else subprocess.DEVNULL, preexec_fn=_die_with_parent, start_new_session=not interactive,
        )
        self.report(f"{definition.name}: started pid {self._procs[definition.name].pid}: {' '.join(definition.command)}")

    def _wait_alive(self, started: float, wanted: set[str] | None = None) -> None:
        wanted = {d.name for d in self.definitions} if wanted is None else wanted
        while not wanted <= self.alive:
            self._drain_alive()
            for name, proc in self._procs.items():
                if name in wanted and proc.poll() is not None:
                    log = self.log_dir / f"{name}.log"
                    raise LaunchError(f"{name} {_describe_exit(proc.returncode)} before it was alive: {_last_line(log)} (log {log})")
            if time.monotonic() - started > self.startup_timeout_s:
                raise LaunchError(f"not alive after {self.startup_timeout_s:.0f} s: {sorted(wanted - self.alive)}")
            time.sleep(0.05)

    def _drain_alive(self) -> list[tuple[str, bool]]:
        changes = []
        while True:
            try:
                key, up = self._alive_events.get_nowait()
            except queue.Empty:
                return changes
            instance = key.split("/")[-1]  # the launcher names each process's instance after its definition
            (self.alive.add if up else self.alive.discard)(instance)
            changes.append((instance, up))

    # ----- restart --------------------------------------------------------------------------
    def restart(self, name: str, grace_s: float = 5.0) -> LauncherEvent:
        """Stop `name` (a service, or `router`) if it still runs, start it again, and wait until it is
        alive (a service: its liveliness token; the router: its locator line). Call it from the
        thread that supervises (requests from elsewhere go through `keys.launcher`)."""
        started = time.monotonic()
        if name == "router":
            assert self._router is not None
            self._end(name, self._router, grace_s)
            self._start_router()
            self._exited.discard(name)
            pid = self._router.pid
        else:
            definition = next((d for d in self.definitions if d.name == name), None)
            if definition is None:
                raise LaunchError(f"unknown service {name!r}; this deployment runs {[d.name for d in self.definitions]} and the router")
            self._end(name, self._procs[name], grace_s)
            self._wait_gone(name, grace_s)
            self._exited.discard(name)
            self._start_service(definition)
            self._wait_alive(time.monotonic(), {name})
            pid = self._procs[name].pid
        seconds = time.monotonic() - started
        self._save_state()
        self.report(f"{name}: restarted, pid {pid}, alive in {seconds:.1f} s")
        self._seq += 1
        return LauncherEvent.now("launcher", self._seq, service=name, kind="restarted", pid=pid, seconds=seconds)

    def _end(self, name: str, proc: subprocess.Popen, grace_s: float) -> None:
        """SIGTERM, then SIGKILL after `grace_s` (a frozen process only obeys SIGKILL)."""
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._exited.add(name)

    def _wait_gone(self, name: str, timeout_s: float) -> None:
        """Until the old process's liveliness token is withdrawn (its instance key is reused)."""
        deadline = time.monotonic() + timeout_s
        while name in self.alive and time.monotonic() < deadline:
            self._drain_alive()
            time.sleep(0.02)
        self.alive.discard(name)

    def request_restart(self, name: str) -> Future:
        """Ask the supervising loop (from any thread) to restart `name`; the Future holds the LauncherEvent."""
        future: Future = Future()
        self._requests.put((name, future), timeout=5.0)
        return future

    def _enqueue_request(self, query: zenoh.Query) -> None:
        """Zenoh callback: only enqueue (never reply from here); past 16 waiting, a request is
        dropped unanswered and counted, and the caller's deadline ends its wait."""
        try:
            self._requests.put_nowait(query)
        except queue.Full:
            self.rejected += 1

    def _serve_requests(self) -> None:
        while True:
            try:
                request = self._requests.get_nowait()
            except queue.Empty:
                return
            if isinstance(request, tuple):
                name, future = request
                try:
                    future.set_result(self.restart(name))
                except Exception as exc:
                    future.set_exception(exc)
                continue
            try:
                if request.payload is None:
                    raise DecodeError("a launcher command needs a LauncherCommand payload")
                command = codec.decode(request.payload.to_bytes(), LauncherCommand)
                request.reply(request.key_expr, codec.encode(self.restart(command.service)))
            except DecodeError as exc:  # counted, not reported: a flood of garbage must not flood the terminal
                self.rejected += 1
                request.reply_err(f"{type(exc).__name__}: {exc}")
            except LaunchError as exc:
                self.report(f"request refused: {exc}")
                request.reply_err(f"{type(exc).__name__}: {exc}")
            finally:
                request.drop()

    # ----- supervise ------------------------------------------------------------------------
    def supervise(self, stop: threading.Event, heartbeat_deadline_s: float = 3.0) -> None:
        """Report liveliness changes, missed heartbeats and exits, and serve restart requests, until `stop` is set."""
        while not stop.wait(0.1):
            self._serve_requests()
            for service, up in self._drain_alive():
                self.report(f"{service}: liveliness {'regained' if up else 'lost'}")
            now = time.monotonic()
            for service in self.alive:
                silent_for = now - self._last_beat.get(service, now)
                if silent_for > heartbeat_deadline_s and service not in self._silent:
                    self._silent.add(service)
                    self.report(f"{service}: no heartbeat for {silent_for:.1f} s (frozen or overloaded)")
                elif silent_for <= heartbeat_deadline_s and service in self._silent:
                    self._silent.discard(service)
                    self.report(f"{service}: heartbeat resumed")
            for name, proc in self._procs.items():
                if name not in self._exited and proc.poll() is not None:
                    self._exited.add(name)
                    self.report(f"{name}: {_describe_exit(proc.returncode)}")
            if self._router is not None and self._router.poll() is not None:
                # every service depends on it: bring it back on the same port at once (the
                # services' Zenoh sessions reconnect by themselves, the launcher's too)
                self.report(f"router: {_describe_exit(self._router.returncode)}; restarting it")
                try:
                    self.restart("router")
                except LaunchError as exc:
                    self.report(f"router: restart failed: {exc}")
                    time.sleep(1.0)

    # ----- stop -----------------------------------------------------------------------------
    def stop(self, grace_s: float = 10.0) -> dict[str, int | None]:
        """Terminate every service (then the router); return their exit codes. Once: a second
        call (after a failed start, say) returns the same codes."""
        if self._stopped is not None:
            return self._stopped
        for proc in self._procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        codes: dict[str, int | None] = {}
        for name, proc in self._procs.items():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.report(f"{name}: did not stop in {grace_s:.0f} s, killing")
                proc.kill()
                proc.wait()
            codes[name] = proc.returncode
            self.report(f"{name}: {_describe_exit(proc.returncode)}")
        if self._session is not None:
            self._session.close()  # also withdraws the launcher's queryable
            self._session = None
        if self._router is not None and self._router.poll() is None:
            self._router.terminate()
            try:
                self._router.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self._router.kill()
                self._router.wait()
        self._stopped = codes
        return codes
