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

REASONS = (None, *(f"timestamp {v}" for v in VERDICTS[1:]), "non-finite velocity", "confidence outside [0, 1]",
           "gate closed")
"""Why a sample does not steer, by code (0: it does)."""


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
    _pending: list | None = None
    """Sound samples not sent yet: [velocity sum, confidence sum, count]."""
    _period_from: float = float("-inf")
    """Where the running send period began (the last send; -inf: send the next sound sample at once)."""

    def convert(self, rows: np.ndarray, timestamps: np.ndarray) -> Iterator[IntentInput | tuple[str, str]]:
        """Yield the stream's sound samples in order — averaged: one intent sample each time the
        newest sound sample is 1/max_rate_hz past the last one sent (the mean of all sound samples
        since; the rest waits for the next chunk) —, ("refused", reason) whenever the stream
        turns unsound (for the plugin to log), and a release when the chunk's newest sample is
        unsound while steering: what the stream says *now* is "do not know". Vectorised: a 1 kHz
        stream costs a loop over runs and sends, not over samples."""
        rows = np.asarray(rows, dtype=np.float64).reshape(len(timestamps), -1)
        if not len(rows):
            return
        self.counts["received"] += len(rows)
        self._count_gaps(rows)
        stamps, verdict = self.stamps.map(timestamps)
        velocity = self.channels.velocity(rows, self.settings.scale)
        ch = self.channels
        confidence = rows[:, ch.confidence] if ch.confidence is not None else np.ones(len(rows))
        code = verdict.astype(np.int64)  # 0 sound, else an index into REASONS
        code[(code == 0) & ~np.all(np.isfinite(velocity), axis=1)] = 4
        code[(code == 0) & ~((confidence >= 0.0) & (confidence <= 1.0))] = 5
        if ch.gate is not None:
            code[(code == 0) & ~(rows[:, ch.gate] >= self.settings.gate_threshold)] = 6
        starts = np.concatenate([[0], np.flatnonzero(np.diff(code)) + 1])  # runs of sound samples or of one reason
        for a, b in zip(starts, np.append(starts[1:], len(rows))):
            if code[a] == 0:
                self.counts["accepted"] += int(b - a)
                yield from self._accumulate(velocity[a:b], confidence[a:b], stamps[a:b])
                continue
            self._pending, self._period_from = None, float("-inf")  # what waited is older than this: it does not steer
            reason = REASONS[code[a]]
            self.counts[reason] += int(b - a)
            if reason != self._reason:
                self._reason = reason
                if reason != "gate closed":
                    yield ("refused", reason)
            if reason == "gate closed":  # the decoder says rest: stop steering at once
                yield from self._release(self._last_yielded)
        if code[-1] != 0:
            yield from self._release(self._last_yielded)

    def _accumulate(self, velocity: np.ndarray, confidence: np.ndarray, stamps: np.ndarray) -> Iterator[IntentInput]:
        """Add a run of sound samples; send the mean whenever a send period is complete (the first
        sound sample after a start, a refusal or a release goes at once)."""
        period = 1.0 / self.settings.max_rate_hz if self.settings.max_rate_hz else 0.0
        begin = 0
        while begin < len(stamps):
            due = np.flatnonzero(stamps[begin:] - self._period_from >= period - 1e-12)
            if not len(due):
                break
            end = begin + int(due[0]) + 1
            yield self._send(velocity[begin:end], confidence[begin:end], float(stamps[end - 1]))
            begin = end
        if begin < len(stamps):
            v, c, n = velocity[begin:].sum(axis=0), float(confidence[begin:].sum()), len(stamps) - begin
            if self._pending is None:
                self._pending = [v, c, n]
            else:
                self._pending = [self._pending[0] + v, self._pending[1] + c, self._pending[2] + n]

    def _send(self, velocity: np.ndarray, confidence: np.ndarray, stamp: float) -> IntentInput:
        """One intent sample: the mean of what waited and `velocity` (stamped with the newest)."""
        v, c, n = velocity.sum(axis=0), float(confidence.sum()), len(velocity)
        if self._pending is not None:
            v, c, n = v + self._pending[0], c + self._pending[1], n + self._pending[2]
            self._pending = None
        self._reason = None
        self.steering = True
        self._last_yielded = self._period_from = stamp
        self.counts["sent"] += 1
        return IntentInput.continuous((v / n).tolist(), stamp, frame=self.settings.frame, units=self.settings.units,
                                      confidence=c / n)

    def release(self, reason: str) -> Iterator[IntentInput | tuple[str, str]]:
        """Stop steering now (the stream stalled or was lost): a release, stamped now, if steering."""
        if reason != self._reason:
            self._reason = reason
            yield ("refused", reason)
        yield from self._release(max(self.stamps.wall_clock(), self._last_yielded))

    def _release(self, stamp: float) -> Iterator[IntentInput]:
        self._pending, self._period_from = None, float("-inf")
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
