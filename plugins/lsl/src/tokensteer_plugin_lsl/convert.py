"""A chunk of LSL samples -> the intent samples it stands for. Pure logic: no LSL, tested alone.

A sample steers only when all of it is sound: finite velocity, a confidence in [0, 1] (if there
is a confidence channel), the gate open (if there is a gate channel) and a usable timestamp
(`timing.StampMapper`). The first unsound sample after sound ones yields a release — the robot
stops being steered at once rather than at the intent service's timeout — and is counted; so is
every one after it, and a release is yielded again only after the stream was sound in between.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from tokensteer_intent.plugin import IntentInput

from .channels import ResolvedMap
from .settings import LslSettings
from .timing import VERDICTS, StampMapper


@dataclass
class ChunkConverter:
    """Turns (rows, timestamps) chunks of one stream into IntentInputs, counting what it refuses."""

    settings: LslSettings
    channels: ResolvedMap
    stamps: StampMapper
    counts: Counter = field(default_factory=Counter)
    """received, accepted, lost (counter gaps), and one count per refusal reason."""
    steering: bool = False
    """Whether the last thing yielded may steer (a sample), or was a release."""
    _last_counter: float | None = None
    _reason: str | None = None

    def convert(self, rows: np.ndarray, timestamps: np.ndarray) -> Iterator[IntentInput | tuple[str, str]]:
        """Yield an IntentInput per usable sample, a release where steering must stop, and
        ("refused", reason) once whenever the stream turns unsound (for the plugin to log)."""
        rows = np.asarray(rows, dtype=np.float64).reshape(len(timestamps), -1)
        self.counts["received"] += len(rows)
        self._count_gaps(rows)
        stamps, verdict = self.stamps.map(timestamps)
        velocity = self.channels.velocity(rows, self.settings.scale)
        ch = self.channels
        for i in range(len(rows)):
            reason = None
            if verdict[i]:
                reason = f"timestamp {VERDICTS[verdict[i]]}"
            elif not np.all(np.isfinite(velocity[i])):
                reason = "non-finite velocity"
            elif ch.confidence is not None and not 0.0 <= rows[i, ch.confidence] <= 1.0:
                reason = "confidence outside [0, 1]"
            elif ch.gate is not None and not rows[i, ch.gate] >= self.settings.gate_threshold:
                reason = "gate closed"
            if reason is not None:
                self.counts[reason] += 1
                yield from self._refuse(reason, now=False)
                continue
            self._reason = None
            self.counts["accepted"] += 1
            self.steering = True
            confidence = float(rows[i, ch.confidence]) if ch.confidence is not None else 1.0
            yield IntentInput.continuous(velocity[i].tolist(), float(stamps[i]), frame=self.settings.frame,
                                         units=self.settings.units, confidence=confidence)

    def release(self, reason: str) -> Iterator[IntentInput | tuple[str, str]]:
        """Stop steering now (the stream stalled or was lost): a release if steering."""
        yield from self._refuse(reason, now=True)

    def _refuse(self, reason: str, now: bool) -> Iterator[IntentInput | tuple[str, str]]:
        """`now`: the release is stamped now (a stall, a loss); else just after the last sound
        sample (a sample in the same chunk may be a moment older than now and must still count)."""
        if reason != self._reason:
            self._reason = reason
            if reason != "gate closed":
                yield ("refused", reason)
        if self.steering:
            self.steering = False
            stamp = max(self.stamps.wall_clock(), self.stamps.last) if now else self.stamps.last + 1e-6
            self.stamps.last = stamp  # later samples must not go back before the release
            self.counts["releases"] += 1
            yield IntentInput.release(stamp)

    def _count_gaps(self, rows: np.ndarray) -> None:
        if self.channels.counter is None or not len(rows):
            return
        counter = rows[:, self.channels.counter]
        prev = np.concatenate([[self._last_counter if self._last_counter is not None else counter[0] - 1], counter[:-1]])
        gaps = counter - prev - 1
        self.counts["lost"] += int(np.sum(gaps[np.isfinite(gaps) & (gaps > 0)]))
        self._last_counter = float(counter[-1])
