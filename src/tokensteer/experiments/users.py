"""The simulated users of the user study: seven people, each with their own reaction time, error
rate, burst length and speed, drawn once from stated ranges (seeded: the same seven every run).

A user is the scripted plugin's oracle (`tokensteer_plugin_scripted.oracle`) with these settings
for every episode that user steers: it looks at the tool and the task's hint (where a person would
steer now), holds the key with the largest remaining error for a burst, releases, and waits a
reaction time before looking again, pressing a wrong key at its error rate. Every press is the
paper's 0.5 m/s; `expected_speed` is how fast the user believes a held key moves the arm (how
short it taps near a goal).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .trials import oracle_user

USERS = 7
"""The paper's study had seven users."""
USER_SEED = 7_000
RANGES: dict[str, tuple[float, float]] = {
    "reaction_s": (0.25, 0.60),  # look-decide-press time between bursts (a visual choice reaction at a keyboard)
    "error_rate": (0.02, 0.10),  # fraction of presses on a wrong key
    "burst_s": (0.30, 0.80),  # the longest a key is held at once (the paper: "a sequence of short bursts")
    "expected_speed": (0.35, 0.65),  # m/s the user expects a held key to move the arm (presses are 0.5 m/s)
}
"""Per-user draws, uniform in [low, high] (s, fraction, s, m/s)."""
SENSITIVITY = {"reaction_s": (0.2, 0.4, 0.8), "error_rate": (0.0, 0.05, 0.15)}
"""The sensitivity grid: reaction time × error rate, the other settings at their ranges' middles."""


@dataclass(frozen=True)
class SimulatedUser:
    """One simulated person: their oracle settings."""

    id: str
    reaction_s: float
    error_rate: float
    burst_s: float
    expected_speed: float

    def settings(self) -> dict[str, float]:
        return {k: v for k, v in asdict(self).items() if k != "id"}

    def plan(self, magnitude: float) -> dict[str, Any]:
        """The episode's user (`EpisodeCommand.detail`): the oracle at `magnitude` m/s a press, as this person."""
        return {**oracle_user(magnitude), "user_id": self.id, **self.settings()}


def population(n: int = USERS, seed: int = USER_SEED) -> list[SimulatedUser]:
    """`n` users, each setting drawn uniformly from its range (rounded: they appear in the report)."""
    rng = np.random.default_rng(seed)
    return [SimulatedUser(f"u{i + 1}", **{k: round(float(rng.uniform(lo, hi)), 3) for k, (lo, hi) in RANGES.items()})
            for i in range(n)]


def middle() -> dict[str, float]:
    """Each range's middle: the settings a sensitivity cell does not vary."""
    return {k: round((lo + hi) / 2, 3) for k, (lo, hi) in RANGES.items()}


def grid_user(reaction_s: float, error_rate: float) -> SimulatedUser:
    """A sensitivity cell's user: this reaction time and error rate, the other settings at the middle."""
    m = middle()
    return SimulatedUser(f"r{reaction_s:g}-e{error_rate:g}", reaction_s=reaction_s, error_rate=error_rate,
                         burst_s=m["burst_s"], expected_speed=m["expected_speed"])
