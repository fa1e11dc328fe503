"""Running trials over the real services: a deployment (started for the run, or joined), one episode a trial.

The experiment is a Zenoh client like any other. Per trial it sets the policy's steering
(`SteeringControl`), asks the sim to start the episode with the simulated user's plan in the
command's detail (the scripted plugin reads it from the `started` event), and collects the sim's
robot states, the policy's decode traces and the episode's events until the sim ends it. The sim's
end event — its success detector, picked block, stage, path metrics — is the only judge.
"""

from __future__ import annotations

import json
import queue
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import zenoh

from tokensteer_proto import codec, robot
from tokensteer_proto.errors import DecodeError
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import (DecodeTrace, EpisodeCommand, EpisodeEvent, PolicySpec, RobotState, ServiceHealth,
                                       SteeringControl)
from tokensteer_proto.settings import ZenohSettings

from ..definitions import ServiceDefinition, load_definitions
from ..launcher import Launcher, client_settings
from .trials import Trial

END_KINDS = ("success", "timeout", "stopped", "error")
ORACLE_OPTIONS = {"burst_s": 0.5, "reaction_s": 0.4, "error_rate": 0.05, "expected_speed": 0.5, "tolerance_m": 0.03}
"""The simulated user (paper appendix: short bursts at 0.5 m/s a key press), seeded per episode."""


class TrialError(RuntimeError):
    """A trial got no answer from the deployment (no start, or no end in time)."""


@dataclass
class DeploymentOptions:
    """How to get the services: start them here (default) or join a running deployment."""

    policy: Path | None = None
    """A trained policy directory (checkpoint/, text_tokenizer/, fast_tokenizer/); None: the shipped embedded one."""
    execute: int | None = None
    """Actions of each chunk the sim runs before the next query; None: what the policy's spec says."""
    real_time: bool = False
    """Step the sim at 15 Hz wall clock (still lockstep on sim time) instead of as fast as possible."""
    sampling: dict[str, str] = field(default_factory=dict)
    """Policy sampling settings (`TOKENSTEER_SAMPLING`, `_SAMPLE_FIRST`, ...), e.g. for multi-modal autonomy."""
    connect: list[str] | None = None
    """Join this router instead of starting services (with `namespace`)."""
    namespace: str | None = None

    def policy_environment(self) -> dict[str, str]:
        env: dict[str, str] = {}
        if self.policy is None:
            env["TOKENSTEER_BACKEND"] = "embedded"
        else:
            root = Path(self.policy).resolve()
            env.update({"TOKENSTEER_BACKEND": "checkpoint", "TOKENSTEER_CHECKPOINT": str(root / "checkpoint"),
                        "TOKENSTEER_TEXT_TOKENIZER": str(root / "text_tokenizer"),
                        "TOKENSTEER_FAST_TOKENIZER": str(root / "fast_tokenizer")})
        execute = self.execute
        if execute is None and self.policy is not None and (Path(self.policy) / "checkpoint" / "tokensteer_arch.json").is_file():
            from tokensteer_policy.settings import EMBEDDED_EXECUTE_STEPS

            execute = EMBEDDED_EXECUTE_STEPS  # built by this project like the embedded one: run it as that is run
        if execute is not None:
            env["TOKENSTEER_EXECUTE_STEPS"] = str(execute)
        env.update({f"TOKENSTEER_{k.upper()}": str(v) for k, v in self.sampling.items()})
        return env

    def describe(self) -> dict[str, Any]:
        if self.connect:
            return {"deployment": f"joined {','.join(self.connect)} namespace {self.namespace} (its own settings)"}
        return {"deployment": "started for the run: every service a process, sim time, lockstep, "
                              + ("15 Hz wall clock" if self.real_time else "as fast as possible"),
                "policy_environment": self.policy_environment()}


def experiment_definitions(options: DeploymentOptions) -> list[ServiceDefinition]:
    """The compose services, set up for experiments: the scripted plugin plays each episode's user."""
    plugin = {"scripted": {"on_episode": True, "mode": "script", **ORACLE_OPTIONS}}
    overrides = {
        "intent": {"TOKENSTEER_INTENT_PLUGINS": "scripted", "TOKENSTEER_PLUGIN_OPTIONS": json.dumps(plugin)},
        "policy": options.policy_environment(),
        "sim": {"TOKENSTEER_REAL_TIME": str(options.real_time).lower(), "TOKENSTEER_RECORD": "false",
                "TOKENSTEER_VIEW_HZ": "0", "TOKENSTEER_INTERRUPT_ON_STEERING": "false"},  # the paper's chunk boundary
    }
    return [replace(d, environment={**d.environment, **overrides.get(d.name, {})}) for d in load_definitions()]


class Deployment:
    """A Zenoh session on a deployment: started here (and stopped after), or joined."""

    def __init__(self, options: DeploymentOptions, report: Callable[[str], None] = print) -> None:
        self.options = options
        self.report = report
        self.launcher: Launcher | None = None
        self.session: zenoh.Session | None = None
        self.keys = Keys(options.namespace or f"exp-{int(time.time())}")

    def __enter__(self) -> "Deployment":
        o = self.options
        if o.connect and not o.namespace:
            raise ValueError("--connect needs --namespace")
        try:
            if o.connect:
                endpoints = list(o.connect)
            else:
                # a loaded machine can take minutes to import torch and LeRobot for the policy
                self.launcher = Launcher(experiment_definitions(o), namespace=self.keys.namespace,
                                         startup_timeout_s=600, report=self.report, sim_time=True)
                self.launcher.start()
                endpoints = self.launcher.router_endpoints
            self.session = zenoh.open((client_settings(endpoints) if o.connect is None else
                                       ZenohSettings(mode="client", connect=endpoints)).to_config())
            self.wait_ready()
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.launcher is not None:
            self.launcher.stop()
            self.launcher = None

    def wait_ready(self, services: tuple[str, ...] = ("sim", "policy", "kinematics", "intent"), timeout_s: float = 60.0) -> None:
        """Until every service's heartbeat says `ok` (kinematics: it has the policy's spec), so the
        first trial runs like the others. Raises TrialError naming the ones that are not."""
        assert self.session is not None
        states: dict[str, str] = {}
        sub = self.session.declare_subscriber(self.keys.health(), lambda s: _note_health(states, s.payload.to_bytes()))
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if all(states.get(n) == "ok" for n in services):
                    return
                time.sleep(0.1)
        finally:
            sub.undeclare()
        raise TrialError(f"services not ready after {timeout_s:.0f} s: "
                         + ", ".join(f"{n}={states.get(n, 'silent')}" for n in services if states.get(n) != "ok"))

    def policy_spec(self, timeout_s: float = 30.0) -> PolicySpec:
        assert self.session is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for reply in self.session.get(self.keys.policy_spec, timeout=5.0):
                if reply.ok is not None:
                    return codec.decode(reply.ok.payload.to_bytes(), PolicySpec)
            time.sleep(0.5)
        raise TrialError(f"no policy answers {self.keys.policy_spec}")


def _note_health(states: dict[str, str], payload: bytes) -> None:
    try:
        health = codec.decode(payload, ServiceHealth)
    except DecodeError:
        return
    states[health.service] = health.state


class TrialRunner:
    """Runs trials one after another on a deployment's session."""

    def __init__(self, session: zenoh.Session, keys: Keys, sender: str = "experiment") -> None:
        self.session = session
        self.keys = keys
        self.sender = sender
        self._seq = 0
        self._inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self._subs = [session.declare_subscriber(k, lambda s: self._inbox.put((str(s.key_expr), s.payload.to_bytes())))
                      for k in (keys.robot_state, keys.policy_trace, keys.sim_events)]
        self._models = {keys.robot_state: RobotState, keys.policy_trace: DecodeTrace, keys.sim_events: EpisodeEvent}

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()

    def _next(self) -> int:
        self._seq += 1
        return self._seq

    def run(self, trial: Trial, timeout_s: float | None = None) -> dict[str, Any]:
        """One episode; returns its record. Raises TrialError when the deployment does not answer."""
        wall0 = time.perf_counter()
        control = SteeringControl(stamp=time.time(), seq=self._next(), sender=self.sender, **trial.control)
        self.session.put(self.keys.policy_control, codec.encode(control))
        command = EpisodeCommand(stamp=time.time(), seq=self._next(), sender=self.sender, action="start", task=trial.task,
                                 seed=trial.seed, instruction=trial.instruction, max_steps=trial.max_steps,
                                 detail=trial.user)
        self._drain()
        replies = list(self.session.get(self.keys.sim_episode, payload=codec.encode(command), timeout=60.0))
        if not replies or replies[0].ok is None:
            why = replies[0].err.payload.to_string() if replies else "no reply"
            raise TrialError(f"the sim did not start {trial.key}: {why}")
        started = codec.decode(replies[0].ok.payload.to_bytes(), EpisodeEvent)
        episode = started.episode_id
        states: dict[int, np.ndarray] = {}
        traces: list[DecodeTrace] = []
        end: EpisodeEvent | None = None
        limit = timeout_s if timeout_s is not None else 120.0 + trial.max_steps * 1.0
        deadline = time.monotonic() + limit
        settle_until = None
        while time.monotonic() < deadline:
            if settle_until is not None and time.monotonic() > settle_until:
                break
            try:
                key, payload = self._inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                msg = codec.decode(payload, self._models[key])
            except (DecodeError, KeyError):
                continue
            if getattr(msg, "episode_id", None) != episode:
                continue
            if isinstance(msg, RobotState):
                states[msg.step] = msg.ee_position
            elif isinstance(msg, DecodeTrace):
                traces.append(msg)
                if end is not None and len(traces) >= _decodes(end):
                    settle_until = time.monotonic() + 0.05
            elif msg.kind in END_KINDS and end is None:
                end = msg
                # the policy publishes a decode's trace on its next tick (<= 0.1 s): wait for the last ones
                settle_until = time.monotonic() + (0.05 if len(traces) >= _decodes(end) else 1.5)
        if end is None:
            self._stop()
            raise TrialError(f"{trial.key}: no end of episode {episode} within {limit:.0f} s")
        return record(trial, started, end, states, traces, time.perf_counter() - wall0)

    def _stop(self) -> None:
        cmd = EpisodeCommand(stamp=time.time(), seq=self._next(), sender=self.sender, action="stop")
        list(self.session.get(self.keys.sim_episode, payload=codec.encode(cmd), timeout=10.0))

    def _drain(self) -> None:
        while True:
            try:
                self._inbox.get_nowait()
            except queue.Empty:
                return


def _decodes(end: EpisodeEvent) -> int:
    """Decodes the episode had: valid chunks plus the invalid ones the arm held for."""
    return int(end.detail.get("chunks", 0) or 0)


def record(trial: Trial, started: EpisodeEvent, end: EpisodeEvent, states: dict[int, np.ndarray],
           traces: list[DecodeTrace], wall_s: float) -> dict[str, Any]:
    """What a trial leaves: the sim's verdict, the tool path, token counts, and (apart) its timing."""
    d = end.detail
    traces = sorted(traces, key=lambda t: t.step)
    steps = int(end.step)
    out: dict[str, Any] = {
        "key": trial.key, "task": trial.task, "seed": trial.seed, "instruction": started.instruction,
        "tags": trial.tags, "control": trial.control, "user": trial.user,
        "end": end.kind, "success": bool(d.get("success", False)), "steps": steps, "sim_s": steps / robot.CONTROL_HZ,
        "progress": d.get("progress"), "holds": d.get("holds"), "chunks": d.get("chunks"),
        "layout": {k: v for k, v in started.detail.items() if k.endswith(("_x", "_y"))},
        "cameras": [started.detail.get("width"), started.detail.get("height")],
        "execute_steps": started.detail.get("execute_steps"),
        "tokens_forced": int(sum(int(t.forced.sum()) for t in traces)),
        "tokens_total": int(sum(len(t.ids) for t in traces)),
        "steered_chunks": sum(1 for t in traces if t.forced.any()),
        "chunk_tokens": [len(t.ids) for t in traces],
        "path": [[round(float(x), 4) for x in states[k]] for k in sorted(states)],
    }
    for name in ("picked", "picked_direction", "target", "target_direction", "stage", "path_length", "path_efficiency",
                 "pick_path_efficiency", "drawer_opening"):
        if name in d:
            out[name] = d[name]
    if trial.keep_traces:
        out["traces"] = [{"step": t.step, "ids": t.ids.tolist(), "forced": t.forced.astype(int).tolist(),
                          "entropy_action": [round(float(x), 5) for x in t.entropy_action],
                          "entropy_full": [round(float(x), 5) for x in t.entropy_full]} for t in traces[: trial.keep_traces]]
    out["timing"] = {"wall_s": round(wall_s, 3),
                     "decode_ms_median": float(np.median([t.total_ms for t in traces])) if traces else None}
    return out
