"""Running trials over the real services: a deployment (started for the run, or joined), one episode a trial.

The experiment is a Zenoh client like any other. Per trial it sets the policy's steering
(`SteeringControl`), asks the sim to start the episode with the simulated user's plan in the
command's detail (the scripted plugin reads it from the `started` event), and collects the sim's
robot states, the policy's decode traces and the episode's events until the sim ends it. The sim's
end event — its success detector, picked block, stage, path metrics — is the only judge.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from tokensteer_policy.policy_dir import PolicyDir
from tokensteer_proto import robot
from tokensteer_proto.messages import DecodeTrace, DirectionIntent, EpisodeEvent, RobotState

from ..client import (Deployment, DeploymentError, DeploymentSettings, IntentSetup, PolicySetup, Sampling, SimSetup,
                      episode_deadline_s)
from ..client.deployment import RobotRequests
from ..client.environment import policy_environment
from .trials import SCRIPT_USER, Trial

ORACLE_OPTIONS = {"burst_s": 0.5, "reaction_s": 0.4, "error_rate": 0.05, "expected_speed": 0.5, "tolerance_m": 0.03}
"""The simulated user (paper appendix: short bursts at 0.5 m/s a key press), seeded per episode."""


class TrialError(RuntimeError):
    """A trial got no answer from the deployment (no start, or no end in time), or its episode
    cannot be judged: decode traces or robot states lost, or the paper's steering missed."""


@dataclass(frozen=True)
class DeploymentOptions:
    """How to get the services: start them here (default) or join a running deployment."""

    policy: Path | None = None
    """A trained policy directory (`PolicyDir`); None: the shipped embedded one."""
    execute: int | None = None
    """Actions of each chunk the sim runs before the next query; None: what the policy's spec says."""
    real_time: bool = False
    """Step the sim at 15 Hz wall clock (still lockstep on sim time) instead of as fast as possible."""
    sampling: Sampling | None = None
    """How the policy samples free tokens (e.g. the first two of the first chunk, for multi-modal autonomy)."""
    connect: list[str] | None = None
    """Join this router instead of starting services (with `namespace`)."""
    namespace: str | None = None
    robots: int = 1
    """Robots (sims) running trials at once against the one policy service, which decodes their
    queries in batches; each trial's record is the one it gets alone (lockstep, row-for-row batches)."""

    def policy_dir(self) -> PolicyDir:
        """The policy directory the deployment serves (when started here)."""
        return PolicyDir(self.policy) if self.policy is not None else PolicyDir.embedded()

    def settings(self) -> DeploymentSettings:
        """The compose services, set up for experiments: the scripted plugin plays each episode's
        user, every service on the sim's clock, the sim in lockstep."""
        plugin = {"scripted": {"on_episode": True, "mode": "script", **ORACLE_OPTIONS}}
        return DeploymentSettings(
            intent=IntentSetup(plugins=("scripted",), plugin_options=plugin),
            policy=PolicySetup(policy=None if self.policy is None else PolicyDir(self.policy), execute_steps=self.execute,
                               sampling=self.sampling),
            sim=SimSetup(real_time=self.real_time, record=False, view_hz=0,
                         interrupt_on_steering=False),  # the paper's chunk boundary
            sim_time=True, prefix="exp", connect=tuple(self.connect) if self.connect else None, namespace=self.namespace,
            robots=self.robots)

    def deployment(self, report: Callable[[str], None] = print) -> Deployment:
        """The experiments' deployment (`with` starts or joins it, and stops what it started)."""
        return Deployment(self.settings(), report=report, sender="experiment")

    def describe(self) -> dict[str, Any]:
        if self.connect:
            return {"deployment": f"joined {','.join(self.connect)} namespace {self.namespace} (its own settings)"}
        return {"deployment": "started for the run: every service a process, sim time, lockstep, "
                              + ("15 Hz wall clock" if self.real_time else "as fast as possible"),
                "policy_environment": policy_environment(self.settings().policy)}


class TrialRunner:
    """Runs trials one after another on one robot of a deployment (a `Deployment`: robot 0)."""

    def __init__(self, deployment: RobotRequests) -> None:
        self.deployment = deployment
        self._stream = deployment.stream()
        self._intents = deployment.stream(("intent",))

    def close(self) -> None:
        self._stream.close()
        self._intents.close()

    def run(self, trial: Trial, timeout_s: float | None = None) -> dict[str, Any]:
        """One episode; returns its record. Raises TrialError when the deployment does not answer."""
        dep = self.deployment
        wall0 = time.perf_counter()
        dep.set_control(**trial.control)
        self._stream.drain()
        self._intents.drain()
        try:
            started = dep.start_episode(trial.task, trial.seed, instruction=trial.instruction, max_steps=trial.max_steps,
                                        detail=trial.user)
        except DeploymentError as exc:
            raise TrialError(f"the sim did not start {trial.key}: {exc}") from exc
        limit = timeout_s if timeout_s is not None else episode_deadline_s(trial.max_steps)
        episode = dep.watch(self._stream, started, max_steps=trial.max_steps, deadline_s=limit)
        if episode.end is None:
            try:
                stopped = f"stopped: {dep.stop_episode(timeout_s=10.0).kind}"
            except DeploymentError as exc:
                stopped = f"and the stop failed too: {exc}"
            raise TrialError(f"{trial.key}: no end of episode {started.episode_id} within {limit:.0f} s ({stopped})")
        check(trial, episode.end, episode.states, episode.traces)
        intents = [m for m in self._intents.drain() if isinstance(m, DirectionIntent)]
        return record(trial, started, episode.end, episode.states, episode.traces, time.perf_counter() - wall0,
                      key_s=held_s(intents, started.stamp, episode.end.stamp))


def check(trial: Trial, end: EpisodeEvent, states: list[RobotState], traces: list[DecodeTrace]) -> None:
    """Refuse an episode that cannot be judged: a decode trace or a robot state that never arrived
    (token counts, entropies or the tool path would be wrong), or, in the paper's protocol (the
    scripted user pressing from the first instant, steering on), a first chunk that was not steered."""
    decodes = int(end.detail.get("chunks") or 0)
    if len(traces) < decodes:
        raise TrialError(f"{trial.key}: {decodes - len(traces)} of {decodes} decode traces lost")
    steps = {s.step for s in states}
    if len(steps) != int(end.step) + 1:
        raise TrialError(f"{trial.key}: {int(end.step) + 1 - len(steps)} of {int(end.step) + 1} robot states lost")
    if trial.user.get("user") == SCRIPT_USER and trial.control.get("enabled", True) and trial.control.get("window_width", 2):
        first = min(traces, key=lambda t: t.step, default=None)
        if first is None or first.step != 0 or first.window_width == 0:  # the rule acted on no position
            raise TrialError(f"{trial.key}: the steering was missed — the first chunk (step "
                             f"{None if first is None else first.step}) was not steered")


def held_s(intents: list[DirectionIntent], start: float, end: float) -> float:
    """Seconds (the intent service's clock: sim time in lockstep) of [start, end] during which the
    user's intent was active — the time a key was held — from the intent service's messages."""
    out = 0.0
    ordered = sorted(intents, key=lambda m: m.stamp)
    for m, nxt in zip(ordered, [*ordered[1:], None]):
        if m.active:
            a, b = max(m.stamp, start), min(end, nxt.stamp if nxt is not None else end)
            out += max(0.0, b - a)
    return round(out, 4)


def record(trial: Trial, started: EpisodeEvent, end: EpisodeEvent, robot_states: list[RobotState],
           traces: list[DecodeTrace], wall_s: float, key_s: float | None = None) -> dict[str, Any]:
    """What a trial leaves: the sim's verdict, the tool path, token counts, the user's share of
    the work (key held, actions from steered chunks), and (apart) its timing."""
    d = end.detail
    traces = sorted(traces, key=lambda t: t.step)
    states = {s.step: s.ee_position for s in robot_states}
    steps = int(end.step)
    out: dict[str, Any] = {
        "key": trial.key, "task": trial.task, "seed": trial.seed, "instruction": started.instruction,
        "tags": trial.tags, "control": trial.control, "user": trial.user,
        "end": end.kind, "success": bool(d.get("success", False)), "steps": steps, "sim_s": steps / robot.CONTROL_HZ,
        "progress": d.get("progress"), "holds": d.get("holds"), "chunks": d.get("chunks"),
        "layout": {k: v for k, v in started.detail.items() if k.endswith(("_x", "_y"))},
        "cameras": [started.detail.get("width"), started.detail.get("height")],
        "execute_steps": started.detail.get("execute_steps"), "max_steps": started.detail.get("max_steps", trial.max_steps),
        "key_s": key_s, "steered_steps": sum(1 for s in {s.step: s for s in robot_states if s.step > 0}.values() if s.steered),
        "tokens_forced": int(sum(int(t.forced.sum()) for t in traces)),
        "tokens_total": int(sum(len(t.ids) for t in traces)),
        "steered_chunks": sum(1 for t in traces if t.forced.any()),
        "chunk_tokens": [len(t.ids) for t in traces],
        "path": [[round(float(x), 4) for x in states[k]] for k in sorted(states)],
    }
    for name in ("picked", "picked_direction", "placed", "placed_direction", "target", "target_direction", "stage",
                 "path_length", "path_efficiency", "pick_path_efficiency", "drawer_opening"):
        if name in d:
            out[name] = d[name]
    if trial.keep_traces:
        out["traces"] = [{"step": t.step, "ids": t.ids.tolist(), "forced": t.forced.astype(int).tolist(),
                          "entropy_action": [_num(x) for x in t.entropy_action],
                          "entropy_full": [_num(x) for x in t.entropy_full]} for t in traces[: trial.keep_traces]]
    out["timing"] = {"wall_s": round(wall_s, 3),
                     "decode_ms_median": float(np.median([t.total_ms for t in traces])) if traces else None}
    return out


def _num(x: float) -> float | None:
    """A trace statistic for JSON: rounded, and None (never 0) where it was not finite."""
    x = float(x)
    return round(x, 5) if np.isfinite(x) else None
