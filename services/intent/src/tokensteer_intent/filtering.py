"""From raw samples to a steering decision: a Kalman filter, then a gate with dwell and hysteresis.

Pure logic: every method takes the time it should act at, so tests drive it with a fake clock.
Two clocks are involved and never mixed: the *source* stamp of each sample (the filter's dt and
the dwell timer: what the user did, when) and the service's *receive* clock `now` (the release
timeout: the source went quiet).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from filterpy.kalman import KalmanFilter
from pydantic import BaseModel, ConfigDict, Field, model_validator

from tokensteer_proto.messages import DIRECTION_VECTORS, RawIntentSample

NAMES: tuple[str, ...] = tuple(DIRECTION_VECTORS)
UNITS = np.array([DIRECTION_VECTORS[n] for n in NAMES], dtype=np.float64)
"""The six named directions as rows of unit vectors (base frame)."""


class FilterSettings(BaseModel):
    """How raw samples become a direction. Every field is overridable (`TOKENSTEER_FILTER__<FIELD>`)."""

    model_config = ConfigDict(extra="forbid")

    process_noise: float = Field(default=8.0, gt=0.0)
    """q: how fast the intended velocity may change, (unit/s)^2 per second (Q = q*dt*I)."""
    measurement_noise: float = Field(default=0.1, gt=0.0)
    """r: variance of one velocity sample, unit^2 (R = r*I). Larger = smoother and slower."""
    on_confidence: float = Field(default=0.7, gt=0.0, le=1.0)
    """A direction may become active only at or above this confidence."""
    off_confidence: float = Field(default=0.3, ge=0.0, le=1.0)
    """An active direction is released below this (hysteresis: off < on)."""
    full_speed: float = Field(default=0.5, gt=0.0)
    """Filtered speed (in the sample's units) at which a continuous sample counts as fully confident."""
    dwell_s: float = Field(default=0.15, ge=0.0, le=5.0)
    """Continuous input: how long a direction must persist before it becomes active or replaces another."""
    dwell_discrete_s: float = Field(default=0.0, ge=0.0, le=5.0)
    """Discrete input (key presses, classifier outputs): the same, usually 0 (act on the first press)."""
    switch_margin: float = Field(default=0.2, ge=0.0, le=2.0)
    """Cosine advantage a new named direction needs over the active one to take over (anti-flicker)."""
    timeout_s: float = Field(default=0.5, gt=0.0, le=60.0)
    """Release when a source has sent nothing for this long."""
    output: Literal["auto", "named", "vector"] = "auto"
    """`auto`: continuous input (a decoded velocity) steers along its filtered vector at its own
    speed, discrete input (a key, a script) by its named direction. `named`: snap everything to
    the six directions. `vector`: every source steers along its filtered unit vector."""
    dwell_cone_deg: float = Field(default=30.0, gt=0.0, lt=90.0)
    """Vector output: during the dwell the heading must stay within this angle of where it was
    when the dwell began (the named output's equivalent is "the same named winner")."""
    screen_up: Literal["forward", "up"] = "forward"
    """Where a screen-frame cursor's +y goes in the base frame (its +x is always `right`)."""
    magnitude: float = Field(default=0.5, gt=0.0, le=2.0)
    """Speed (m/s) of discrete input and of `normalized` input under named output; under vector
    output a `normalized` speed s steers at s * magnitude (1.0 = the decoder's full speed). `m/s`
    input and a press that names its speed keep their own."""
    max_magnitude: float = Field(default=1.0, gt=0.0, le=2.0)
    """Upper bound on the magnitude of `m/s` input and of a press's own speed."""

    @model_validator(mode="after")
    def _hysteresis(self) -> FilterSettings:
        if self.off_confidence >= self.on_confidence:
            raise ValueError(f"off_confidence {self.off_confidence} must be below on_confidence {self.on_confidence}")
        return self


def to_base(sample: RawIntentSample, screen_up: str) -> np.ndarray:
    """A continuous sample's velocity as a 3-D base-frame vector."""
    v = np.asarray(sample.velocity, dtype=np.float64)
    if sample.frame == "screen":
        up = np.asarray(DIRECTION_VECTORS[screen_up])
        right = np.asarray(DIRECTION_VECTORS["right"])
        z = v[2] if v.shape[0] == 3 else 0.0
        return v[0] * right + v[1] * up + z * np.asarray(DIRECTION_VECTORS["up" if screen_up == "forward" else "back"])
    return v if v.shape[0] == 3 else np.array([v[0], v[1], 0.0])


class VelocityKalman:
    """Constant-velocity Kalman filter on a 3-D velocity (filterpy): x = v, F = I, H = I.

    The model says the intended velocity stays the same between samples, up to a random walk of
    intensity q; each sample measures it with variance r. dt comes from the source's stamps.
    """

    def __init__(self, q: float, r: float) -> None:
        self.q, self.r = q, r
        self.kf = KalmanFilter(dim_x=3, dim_z=3)
        self.kf.F = np.eye(3)
        self.kf.H = np.eye(3)
        self.kf.R = np.eye(3) * r
        self.last_stamp: float | None = None

    def reset(self) -> None:
        self.last_stamp = None

    def update(self, z: np.ndarray, stamp: float) -> np.ndarray:
        if self.last_stamp is None:
            self.kf.x = np.asarray(z, dtype=np.float64).reshape(3, 1).copy()
            self.kf.P = np.eye(3) * self.r
        else:
            dt = max(0.0, stamp - self.last_stamp)
            self.kf.predict(Q=np.eye(3) * self.q * dt)
            self.kf.update(np.asarray(z, dtype=np.float64).reshape(3, 1))
        self.last_stamp = stamp
        return self.kf.x.reshape(3).copy()


@dataclass(frozen=True)
class GateState:
    """What one source asks for right now."""

    active: bool
    direction: str | None = None
    vector: tuple[float, float, float] | None = None
    magnitude: float = 0.0
    confidence: float = 0.0
    reason: str = "rest"
    """Why: `rest`, `activated`, `switched`, `held`, `released`, `timeout`, `low-confidence`."""


IDLE = GateState(active=False)


class DirectionGate:
    """One source's filter and gate: rest until a direction is confident and stable, then hold it."""

    def __init__(self, settings: FilterSettings) -> None:
        self.s = settings
        self.kalman = VelocityKalman(settings.process_noise, settings.measurement_noise)
        self.state: GateState = IDLE
        self.last_received: float | None = None
        self._candidate: str | None = None
        self._candidate_since = 0.0
        self._anchor: np.ndarray | None = None
        """Vector output: the heading the running dwell started at."""
        self._cone_cos = float(np.cos(np.radians(settings.dwell_cone_deg)))
        self.estimate = np.zeros(3)

    def vector_output(self, kind: str) -> bool:
        """Does a sample of this kind steer along its own vector (True) or a named direction?"""
        return self.s.output == "vector" or (self.s.output == "auto" and kind == "continuous")

    def _named(self, unit: np.ndarray) -> tuple[str, np.ndarray]:
        cos = UNITS @ unit
        return NAMES[int(np.argmax(cos))], cos

    def _reset(self, reason: str) -> GateState:
        self.kalman.reset()
        self._candidate = self._anchor = None
        self.state = GateState(active=False, reason=reason)
        return self.state

    def feed(self, sample: RawIntentSample, now: float) -> GateState:
        """Take one validated sample received at `now`; return the new state."""
        self.last_received = now
        if sample.kind == "release":
            return self._reset("released")
        stamp = sample.source_stamp
        if sample.kind == "discrete":
            self.kalman.reset()
            unit = np.asarray(DIRECTION_VECTORS[sample.direction])
            confidence = sample.confidence
            magnitude = min(sample.magnitude, self.s.max_magnitude) if sample.magnitude is not None else self.s.magnitude
            dwell = self.s.dwell_discrete_s
        else:
            v = self.kalman.update(to_base(sample, self.s.screen_up), stamp)
            self.estimate = v
            speed = float(np.linalg.norm(v))
            if speed < 1e-9:
                return self._settle(GateState(active=False, reason="rest"))
            unit = v / speed
            confidence = float(sample.confidence * min(1.0, speed / self.s.full_speed))
            magnitude = self._speed(speed, sample.units, self.vector_output(sample.kind))
            dwell = self.s.dwell_s
        return self._gate(unit, confidence, magnitude, dwell, stamp, self.vector_output(sample.kind))

    def _speed(self, speed: float, units: str, vector: bool) -> float:
        """m/s to steer at for a filtered continuous speed in `units`."""
        if units == "m/s":
            return min(speed, self.s.max_magnitude)
        return min(speed * self.s.magnitude, self.s.max_magnitude) if vector else self.s.magnitude

    def _settle(self, state: GateState) -> GateState:
        self._candidate = self._anchor = None
        self.state = state
        return state

    def _gate(self, unit: np.ndarray, confidence: float, magnitude: float, dwell: float, stamp: float,
              vector: bool) -> GateState:
        best, cos = self._named(unit)
        cur = self.state
        if cur.active:
            if confidence < self.s.off_confidence:
                return self._settle(GateState(active=False, reason="low-confidence"))
            target = cur.direction
            if vector:
                held = np.asarray(cur.vector)
                if float(held @ unit) >= self._cone_cos:  # a turn within the cone is followed at once
                    self._candidate = self._anchor = None
                    return self._emit(None, unit, magnitude, confidence, "held", vector)
                if self._stable_heading(unit, stamp, dwell):  # a wider turn must dwell first
                    return self._emit(None, unit, magnitude, confidence, "switched", vector)
                return self._emit(None, held, magnitude, confidence, "held", vector)
            if cur.direction is None:  # was steering along a vector: the named input takes over at once
                target = best
            elif best != cur.direction:
                advantage = cos[NAMES.index(best)] - cos[NAMES.index(cur.direction)]
                if advantage > self.s.switch_margin and self._stable(best, stamp, dwell):
                    target = best
                elif advantage <= self.s.switch_margin:
                    self._candidate = None
            else:
                self._candidate = None
            reason = "switched" if target != cur.direction else "held"
            return self._emit(target, unit, magnitude, confidence, reason, vector)
        if confidence < self.s.on_confidence:
            return self._settle(GateState(active=False, reason="rest"))
        stable = self._stable_heading(unit, stamp, dwell) if vector else self._stable(best, stamp, dwell)
        if not stable:
            self.state = GateState(active=False, reason="dwell")
            return self.state
        return self._emit(best, unit, magnitude, confidence, "activated", vector)

    def _stable(self, candidate: str, stamp: float, dwell: float) -> bool:
        """Has `candidate` been the winner continuously for `dwell` seconds (source clock)?"""
        if self._candidate != candidate:
            self._candidate, self._candidate_since = candidate, stamp
        return self._dwelt(stamp, dwell)

    def _stable_heading(self, unit: np.ndarray, stamp: float, dwell: float) -> bool:
        """Has the heading stayed within `dwell_cone_deg` of where it was for `dwell` seconds?"""
        if self._anchor is None or float(self._anchor @ unit) < self._cone_cos:
            self._anchor, self._candidate_since = unit.copy(), stamp
        return self._dwelt(stamp, dwell)

    def _dwelt(self, stamp: float, dwell: float) -> bool:
        if stamp - self._candidate_since >= dwell:
            self._candidate = self._anchor = None
            return True
        return False

    def _emit(self, direction: str | None, unit: np.ndarray, magnitude: float, confidence: float, reason: str,
              vector_output: bool) -> GateState:
        if not vector_output:
            vector = DIRECTION_VECTORS[direction]
        else:
            vector = tuple(float(x) for x in unit)
            best, cos = self._named(unit)
            direction = best if cos.max() > 1.0 - 1e-9 else None
        self.state = GateState(True, direction, vector, float(magnitude), float(min(1.0, confidence)), reason)
        return self.state

    def check(self, now: float) -> GateState:
        """Apply the release timeout at receive time `now`."""
        if self.last_received is not None and now - self.last_received > self.s.timeout_s:
            if self.state.active or self.kalman.last_stamp is not None:
                return self._reset("timeout")
        return self.state
