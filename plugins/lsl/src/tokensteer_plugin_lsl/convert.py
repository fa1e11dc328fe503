"""A chunk of LSL samples -> the intent samples it stands for. Pure logic: no LSL, tested alone.

A sample steers only when all of it is sound: finite velocity, a confidence in [0, 1] (if there
is a confidence channel), the gate open (if there is a gate channel) and a usable timestamp
(`timing.StampMapper`). An unsound sample is dropped and counted. When the newest sample of a
chunk is unsound (the stream says, as of now, that it does not know) a release follows — the
robot stops being steered at once rather than at the intent service's timeout — once, until
the stream is sound and steering again. A glitch followed by sound samples (a stale backlog
before fresh ones) is dropped without stopping the steering. A closed gate releases at once.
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
    _last_yielded: float = float("-inf")

    def convert(self, rows: np.ndarray, timestamps: np.ndarray) -> Iterator[IntentInput | tuple[str, str]]:
        """Yield the chunk's sound samples in order (averaged into bins of 1/max_rate_hz),
        ("refused", reason) whenever the stream turns unsound (for the plugin to log), and a
        release when the chunk's newest sample is unsound while steering: what the stream says
        *now* is "do not know"."""
        rows = np.asarray(rows, dtype=np.float64).reshape(len(timestamps), -1)
        self.counts["received"] += len(rows)
        self._count_gaps(rows)
        stamps, verdict = self.stamps.map(timestamps)
        velocity = self.channels.velocity(rows, self.settings.scale)
        confidence = rows[:, self.channels.confidence] if self.channels.confidence is not None else np.ones(len(rows))
        rate = self.settings.max_rate_hz
        pending: list[int] = []
        reason = None
        for i in range(len(rows)):
            reason = self._unsound(rows[i], velocity[i], confidence[i], int(verdict[i]))
            if reason is None:
                self.counts["accepted"] += 1
                if pending and (not rate or np.floor(stamps[i] * rate) != np.floor(stamps[pending[-1]] * rate)):
                    yield self._sample(pending, velocity, confidence, stamps)
                    pending = []
                pending.append(i)
                continue
            if pending:
                yield self._sample(pending, velocity, confidence, stamps)
                pending = []
            self.counts[reason] += 1
            if reason != self._reason:
                self._reason = reason
                if reason != "gate closed":
                    yield ("refused", reason)
            if reason == "gate closed":  # the decoder says rest: stop steering at once
                yield from self._release(self._last_yielded)
        if pending:
            yield self._sample(pending, velocity, confidence, stamps)
        if reason is not None:
            yield from self._release(self._last_yielded)

    def _unsound(self, row: np.ndarray, velocity: np.ndarray, confidence: float, verdict: int) -> str | None:
        """Why this sample must not steer, or None."""
        if verdict:
            return f"timestamp {VERDICTS[verdict]}"
        if not np.all(np.isfinite(velocity)):
            return "non-finite velocity"
        if not 0.0 <= confidence <= 1.0:
            return "confidence outside [0, 1]"
        if self.channels.gate is not None and not row[self.channels.gate] >= self.settings.gate_threshold:
            return "gate closed"
        return None

    def _sample(self, idx: list[int], velocity: np.ndarray, confidence: np.ndarray, stamps: np.ndarray) -> IntentInput:
        """One intent sample for sound samples `idx` (their mean; stamped with the newest)."""
        self._reason = None
        self.steering = True
        self._last_yielded = float(stamps[idx[-1]])
        self.counts["sent"] += 1
        return IntentInput.continuous(velocity[idx].mean(axis=0).tolist(), self._last_yielded, frame=self.settings.frame,
                                      units=self.settings.units, confidence=float(confidence[idx].mean()))

    def release(self, reason: str) -> Iterator[IntentInput | tuple[str, str]]:
        """Stop steering now (the stream stalled or was lost): a release, stamped now, if steering."""
        if reason != self._reason:
            self._reason = reason
            yield ("refused", reason)
        yield from self._release(max(self.stamps.wall_clock(), self._last_yielded))

    def _release(self, stamp: float) -> Iterator[IntentInput]:
        if self.steering:
            self.steering = False
            self._last_yielded = stamp
            self.stamps.last = max(self.stamps.last, stamp)  # later samples must not go back before it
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
