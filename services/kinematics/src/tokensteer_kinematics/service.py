"""The kinematics service: DirectionIntent + RobotState + PolicySpec -> SteeringTokens.

It asks the policy for its spec at start (retrying until one answers) and recompiles whenever
the policy publishes a new one. An active intent is turned into tokens at once and then again
at `publish_hz` from the newest robot state until it is released or goes quiet for
`intent_hold_s`, which is announced with a SteeringRelease (so the policy stops injecting at once
instead of at the tokens' expiry); every message expires `ttl_s` after it is made. Bad intents, a missing or
unusable spec and stale robot state are typed errors: counted (by error class), logged, never fatal.
With `use_sim_time` all of these times are sim time, and in lockstep the sim's clock sync makes the
tokens of each new instant from its new robot state before the sim goes on.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from tokensteer_proto.clock import SimClock
from tokensteer_proto.errors import SpecMismatchError, StaleError, TokensteerError
from tokensteer_proto.messages import DirectionIntent, PolicySpec, RobotState, SimTime, SteeringRelease
from tokensteer_proto.robot import CONTROL_HZ
from tokensteer_proto.runtime import Service
from tokensteer_proto.settings import ServiceSettings

from .model import PandaModel
from .steering import Limits, SteeringSpec, resolve_direction, steering_tokens


class KinematicsSettings(ServiceSettings):
    """Settings of the kinematics service (env `TOKENSTEER_<FIELD>`)."""

    ttl_s: float = Field(default=0.3, gt=0.0, le=10.0)
    """Steering tokens must not be injected later than this after they were made (s)."""
    state_max_age_s: float = Field(default=0.5, gt=0.0, le=10.0)
    """Robot state older than this (since it arrived) is stale: no tokens are made from it (s)."""
    intent_hold_s: float = Field(default=1.0, gt=0.0, le=60.0)
    """An active intent not refreshed for this long is dropped (s)."""
    intent_max_age_s: float = Field(default=1.0, gt=0.0, le=60.0)
    """An active intent stamped more than this before (or after: clock skew) now is refused as
    stale: a replayed or delayed command must not steer (s)."""
    publish_hz: float = Field(default=CONTROL_HZ, gt=0.0, le=200.0)
    """Rate at which tokens are re-made from fresh state while an intent is active."""
    spec_timeout_s: float = Field(default=3.0, gt=0.0, le=30.0)
    """How long one spec query waits for the policy (s): it is answered between decodes, which a
    loaded CPU can stretch past a second (a restarted kinematics never got a spec at 0.5 s)."""
    spec_retry_s: float = Field(default=1.0, gt=0.0, le=60.0)
    """How often the spec is asked for again while none is known (s)."""
    damping_threshold: float = Field(default=0.05, gt=0.0)
    """Smallest Jacobian singular value (m/rad) below which the pseudo-inverse is damped."""
    damping_max: float = Field(default=0.05, ge=0.0)
    """Damping at a singularity."""
    velocity_fraction: float = Field(default=1.0, gt=0.0, le=1.0)
    """Fraction of the Panda's joint-velocity limits steering may use."""
    position_margin: float = Field(default=0.02, ge=0.0, le=0.5)
    """Closest a joint may get to its position limit within the horizon (rad)."""
    fit_range: bool = True
    """Scale the whole velocity into the policy's encodable action range instead of clipping joints."""


class KinematicsService(Service):
    """Publishes SteeringTokens for the active DirectionIntent."""

    name = "kinematics"
    clock_upstream = ("intent",)
    settings: KinematicsSettings

    def __init__(self, settings: KinematicsSettings, model: PandaModel | None = None) -> None:
        super().__init__(settings)
        self.tick_hz = settings.publish_hz
        self._model = model or PandaModel()
        self._limits = Limits(settings.damping_threshold, settings.damping_max, settings.velocity_fraction,
                              settings.position_margin)
        self._spec: SteeringSpec | None = None
        self._spec_fingerprint = ""
        self._next_spec_try = 0.0
        self._intent: DirectionIntent | None = None
        self._intent_at = 0.0
        self._steered_at = float("-inf")
        self._synced_at = float("-inf")
        self._last_error = ""

    @property
    def spec(self) -> SteeringSpec | None:
        """The compiled policy spec in use (None until a policy answered)."""
        return self._spec

    def setup(self) -> None:
        self.subscribe(self.keys.intent_direction, DirectionIntent, self.on_intent)
        self.subscribe(self.keys.policy_spec, PolicySpec, self.on_spec, fifo=True)
        self._state = self.subscribe(self.keys.robot_state, RobotState)
        if isinstance(self.clock, SimClock):
            self.serve(self.keys.clock_sync(self.name), SimTime, self.on_clock_sync)
        self.set_health("degraded", "waiting for the policy spec")

    # ----- spec ---------------------------------------------------------------------------
    def _fetch_spec(self) -> None:
        self._next_spec_try = time.monotonic() + self.settings.spec_retry_s
        try:
            spec = self.query(self.keys.policy_spec, None, PolicySpec, self.settings.spec_timeout_s)
        except TokensteerError as exc:  # QueryError or DecodeError
            self._failed(exc, quiet=True)
            return
        self.on_spec(spec)

    def on_spec(self, spec: PolicySpec) -> None:
        """Install a (new) policy spec; an unusable one is refused and the old one kept."""
        try:
            compiled = SteeringSpec.from_policy_spec(spec)
        except TokensteerError as exc:
            self._failed(exc)
            raise
        fingerprint = f"{compiled.version}:{compiled.tokenizer.fingerprint()}"
        if fingerprint == self._spec_fingerprint:
            return
        self._spec, self._spec_fingerprint = compiled, fingerprint
        self.count("specs")
        self.set_health("ok", f"spec {compiled.version}")
        self.log.info("spec", extra={"spec_version": compiled.version, "vocab": compiled.tokenizer.vocab_size,
                                     "horizon": compiled.horizon, "normalization": compiled.normalizer.mode})

    # ----- intents ------------------------------------------------------------------------
    def on_intent(self, intent: DirectionIntent) -> None:
        if not intent.active:
            if self._intent is not None:
                self.count("released")
                self._release("released")
            self._intent = None
            return
        try:
            age = self.clock.now() - intent.stamp  # stamps are on the service clock: sim time in lockstep
            if abs(age) > self.settings.intent_max_age_s:
                raise StaleError(f"intent stamped {age:+.3f} s ago (limit ±{self.settings.intent_max_age_s} s)")
            resolve_direction(intent.direction, intent.vector)
        except TokensteerError as exc:
            self._failed(exc)
            raise
        previous, self._intent, self._intent_at = self._intent, intent, self.clock.monotonic()
        if not _same_command(previous, intent):
            self._steer()  # a new command is steered at once; a repeat only keeps it alive

    def tick(self, now: float) -> None:
        if self._spec is None and time.monotonic() >= self._next_spec_try:
            self._fetch_spec()
        if self._intent is not None:
            if self.clock.monotonic() - self._intent_at > self.settings.intent_hold_s:
                self._intent = None
                self.count("intent_expired")
                self._release("expired")
                return
            # on sim time, once per publish period of sim time: nothing is re-made while time stands still
            if not isinstance(self.clock, SimClock) or self.clock.monotonic() - self._steered_at >= 1.0 / self.settings.publish_hz - 1e-9:
                self._steer()

    def on_clock_sync(self, request: SimTime) -> SimTime:
        """Lockstep: move to this time, take in the intent service's intent for it (and the state
        that came before), make this instant's tokens from its state (if steering), then answer.
        Asked again for the same time (the policy does, before it decodes), it only answers: its
        answer follows the tokens on their way."""
        assert isinstance(self.clock, SimClock)
        if request.time <= self._synced_at:
            return self.message(SimTime, time=request.time, step=request.step, episode_id=request.episode_id)
        self.clock.advance(request.time)
        self.sync_upstream(request)
        if self._spec is None:
            self._next_spec_try = 0.0  # ask now: this instant's tokens need it
        self._steered_at = float("-inf")
        self.tick(request.time)
        self._synced_at = request.time
        return self.message(SimTime, time=request.time, step=request.step, episode_id=request.episode_id)

    def _steer(self) -> None:
        intent = self._intent
        assert intent is not None
        try:
            if self._spec is None:
                raise SpecMismatchError("no policy spec yet: cannot speak the policy's tokens")
            state = self._state.latest()
            age = self._state.age()
            if state is None or age > self.settings.state_max_age_s:
                raise StaleError(f"robot state is {age:.3f}s old (limit {self.settings.state_max_age_s}s)")
            tokens = steering_tokens(
                intent.direction, intent.vector, intent.magnitude, state.joint_position, state.gripper_position,
                self._spec, sender=self.sender, seq=self.next_seq(), ttl_s=self.settings.ttl_s,
                episode_id=state.episode_id, now=self.clock.now(), model=self._model, limits=self._limits,
                fit_range=self.settings.fit_range,
            )
        except TokensteerError as exc:
            self._failed(exc, quiet=True)
            return
        self._steered_at = self.clock.monotonic()
        self.publish(self.keys.steering_tokens, tokens)
        self._last_error = ""
        if tokens.speed_scale < 0.999:
            self.count("scaled")

    def _release(self, reason: str) -> None:
        """Tell the policy (and anyone else) that the tokens sent so far no longer stand."""
        state = self._state.latest()
        self.publish(self.keys.steering_release, self.message(
            SteeringRelease, episode_id=state.episode_id if state is not None else None, reason=reason))

    def _failed(self, exc: TokensteerError, *, quiet: bool = False) -> None:
        """Count an error by class; when `quiet` (nobody re-raises it), log it only when it changes."""
        kind = type(exc).__name__
        self.count(kind)
        if quiet and kind != self._last_error:
            self.log.warning("refused", extra={"error": kind, "reason": str(exc)[:300]})
        self._last_error = kind


def _same_command(a: DirectionIntent | None, b: DirectionIntent) -> bool:
    """True if `b` asks for the same motion as `a` (a re-sent intent)."""
    return (a is not None and a.direction == b.direction and a.magnitude == b.magnitude
            and a.vector is not None and b.vector is not None and bool(np.array_equal(a.vector, b.vector)))


def main() -> int:
    """Entry point: `python -m tokensteer_kinematics`."""
    return KinematicsService(KinematicsSettings()).run()


__all__ = ["KinematicsService", "KinematicsSettings", "main"]
