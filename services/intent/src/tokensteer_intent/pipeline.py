"""Many sources in, one steering decision out, at a steady rate. Pure logic with a fake-able clock.

Each source has its own `DirectionGate`. The first source to become active owns the output until
it releases (or times out); then the most recently activated other active source takes over, if
any. While a direction is active it is re-sent every `1/rate_hz` s (and at once on any change);
a release is sent once at once, then re-sent every `1/idle_rate_hz` s so late joiners learn it.
While the owner's samples stream in, re-sends ride on them (see `poll`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from tokensteer_proto.messages import RawIntentSample

from .filtering import IDLE, DirectionGate, FilterSettings, GateState


class OutputSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rate_hz: float = Field(default=20.0, gt=0.0, le=1000.0)
    """Re-send rate of an active direction."""
    idle_rate_hz: float = Field(default=1.0, ge=0.0, le=100.0)
    """Re-send rate of the released state (0: send it once only)."""
    vector_step_deg: float = Field(default=5.0, ge=0.0, le=90.0)
    """A steering vector that turned more than this since the last message is sent at once; a
    smaller turn rides on the next steady re-send (a 1 kHz decoder does not send 1,000 messages a second)."""
    speed_step: float = Field(default=0.05, ge=0.0, le=2.0)
    """Likewise for a change of speed (m/s)."""


@dataclass(frozen=True)
class Decision:
    """One message to publish: the owner's state (or a release)."""

    state: GateState
    source: str
    changed: bool
    """True when this differs from the last decision sent (activation, switch, release)."""


class IntentPipeline:
    def __init__(self, filter_settings: FilterSettings, output: OutputSettings | None = None) -> None:
        self.fs = filter_settings
        self.out = output or OutputSettings()
        self.gates: dict[str, DirectionGate] = {}
        self._activated_at: dict[str, float] = {}
        self.owner: str | None = None
        self._last_sent: tuple | None = None
        self._last_state: GateState = IDLE
        self._step_cos = math.cos(math.radians(self.out.vector_step_deg))
        self._last_sent_at = float("-inf")
        self._last_source = "intent"

    def gate(self, source: str) -> DirectionGate:
        if source not in self.gates:
            self.gates[source] = DirectionGate(self.fs)
        return self.gates[source]

    def feed(self, sample: RawIntentSample, now: float) -> Decision | None:
        """A validated sample arrived at `now`; returns a message to send now, if any."""
        gate = self.gate(sample.source)
        was = gate.state.active
        state = gate.feed(sample, now)
        if state.active and not was:
            self._activated_at[sample.source] = now
        return self.poll(now, sample=True)

    def poll(self, now: float, sample: bool = False) -> Decision | None:
        """Apply timeouts and the steady rate; returns a message to send now, if any.

        A quiet owner (a held key between repeats, a single scripted press) is re-sent every period.
        While the owner's samples stream in (one within the last period), a poll between samples
        waits half a period longer, so the re-send rides on the next sample (`sample=True` from
        `feed`) and carries its effect."""
        for gate in self.gates.values():
            gate.check(now)
        owner = self._choose()
        if owner is not None:
            state = self.gates[owner].state
        else:  # released: keep the last owner's reason (released / timeout / low-confidence)
            state = self.gates[self.owner].state if self.owner is not None else IDLE
        source = owner or (self.owner or self._last_source)
        if owner is not None:
            self._last_source = owner
        self.owner = owner
        key = (state.active, state.direction, owner) if state.active else (False,)
        changed = key != self._last_sent or (state.active and self._moved(state))
        period = 1.0 / self.out.rate_hz if state.active else (1.0 / self.out.idle_rate_hz if self.out.idle_rate_hz else None)
        if period is not None and state.active and not sample and self._streaming(owner, now, period):
            period *= 1.5
        due = changed or (period is not None and now - self._last_sent_at >= period)
        if not due:
            return None
        self._last_sent, self._last_sent_at, self._last_state = key, now, state
        return Decision(state, source, changed)

    def _moved(self, state: GateState) -> bool:
        """Has the steering vector or speed changed by more than a step since the last message?"""
        last = self._last_state
        if last.vector is None or state.vector is None:
            return True
        cos = sum(a * b for a, b in zip(last.vector, state.vector))
        return cos < self._step_cos - 1e-12 or abs(state.magnitude - last.magnitude) > self.out.speed_step

    def _streaming(self, source: str, now: float, period: float) -> bool:
        """The source's last sample came within the last period (its next one is due soon)."""
        last = self.gates[source].last_received
        return last is not None and now - last < period

    def _choose(self) -> str | None:
        if self.owner is not None and self.gates[self.owner].state.active:
            return self.owner
        active = [s for s, g in self.gates.items() if g.state.active]
        if not active:
            return None
        return max(active, key=lambda s: self._activated_at.get(s, 0.0))
