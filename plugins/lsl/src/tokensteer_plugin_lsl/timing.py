"""LSL timestamps to the service's clock, and which samples are too far off in time to steer.

An LSL timestamp is the *outlet's* `local_clock()` (a steady clock) when the sample was made.
`inlet.time_correction()` is the offset to add to bring it onto this machine's LSL clock (liblsl
measures it in the background, NTP-style); adding `time.time() - local_clock()` brings it onto the
wall clock the intent service stamps and times out by. A sample is then refused, never steered on,
when it claims to come from the future (beyond `max_future_s`: a broken or unsynchronised clock),
is older than `max_age_s` (a backlog after a stall: what the user wanted then is not what they
want now), or goes back before the last accepted one.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

VERDICTS = ("ok", "future", "stale", "backwards")


@dataclass
class StampMapper:
    """Maps chunks of LSL timestamps onto the wall clock and sorts out those not to use."""

    max_future_s: float
    max_age_s: float
    lsl_clock: Callable[[], float]
    wall_clock: Callable[[], float] = time.time
    correction: float = 0.0
    """The inlet's time correction (s): remote LSL clock -> local LSL clock."""
    last: float = float("-inf")
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(VERDICTS, 0))

    def __post_init__(self) -> None:
        self._local_to_wall = self.wall_clock() - self.lsl_clock()

    def refresh(self) -> None:
        """Follow a wall-clock step (NTP): re-measure the offset when it moved by over 10 ms."""
        offset = self.wall_clock() - self.lsl_clock()
        if abs(offset - self._local_to_wall) > 0.01:
            self._local_to_wall = offset

    def map(self, timestamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(wall-clock stamps, verdict index per sample: 0 ok, 1 future, 2 stale, 3 backwards)."""
        now = self.wall_clock()
        stamps = np.asarray(timestamps, dtype=np.float64) + self.correction + self._local_to_wall
        verdict = np.zeros(len(stamps), dtype=np.int8)
        verdict[~np.isfinite(stamps)] = 1
        verdict[stamps > now + self.max_future_s] = 1
        verdict[(verdict == 0) & (stamps < now - self.max_age_s)] = 2
        ok = np.where(verdict == 0, stamps, -np.inf)
        before = np.maximum.accumulate(np.concatenate([[self.last], ok]))[:-1]  # the newest accepted before each
        verdict[(verdict == 0) & (stamps < before)] = 3  # in order: none may go back before the last
        self.last = float(max(self.last, ok.max(initial=-np.inf)))
        for k, name in enumerate(VERDICTS):
            self.counts[name] += int(np.sum(verdict == k))
        return stamps, verdict
