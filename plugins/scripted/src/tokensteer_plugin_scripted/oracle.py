"""The simulated user: looks at the end-effector and the goal, presses keys toward the goal.

Like a person at a keyboard it presses in bursts (`burst_s` of a held key), then waits a reaction
time (`reaction_s`, jittered) before looking again, and with probability `error_rate` presses a
wrong key. It presses along the axis with the largest remaining error, so it moves in straight
axis-aligned legs, as users of the six-direction interface do.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from tokensteer_proto.messages import DIRECTION_VECTORS

AXES = {name: np.array(vector) for name, vector in DIRECTION_VECTORS.items()}


@dataclass(frozen=True)
class OracleSettings:
    tolerance_m: float = 0.03
    """A subgoal within this distance (per axis) counts as reached."""
    burst_s: float = 0.5
    """Longest key hold; nearer the goal the user taps shorter (distance / expected_speed)."""
    min_burst_s: float = 0.05
    expected_speed: float = 0.5
    """The speed (m/s) the user expects a held key to move the arm (the paper: 0.5 m/s a press)."""
    reaction_s: float = 0.4
    reaction_jitter: float = 0.25
    """Relative spread of the reaction time (uniform +-)."""
    error_rate: float = 0.05
    axes: tuple[str, ...] = tuple(AXES)
    """Directions the user may press (e.g. drop up/down for a planar task)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.error_rate <= 1.0:
            raise ValueError(f"error_rate {self.error_rate} not in [0, 1]")
        if self.burst_s <= 0 or self.reaction_s < 0 or self.tolerance_m <= 0:
            raise ValueError("burst_s and tolerance_m must be > 0, reaction_s >= 0")
        unknown = set(self.axes) - set(AXES)
        if unknown:
            raise ValueError(f"unknown axes {sorted(unknown)}")


EPISODE_FIELDS = ("tolerance_m", "burst_s", "min_burst_s", "expected_speed", "reaction_s", "reaction_jitter", "error_rate")
"""The numeric settings an episode may give its own user (`EpisodeCommand.detail`): one simulated
person of a population, each with their own reaction time, error rate, burst length and speed."""


def oracle_for(base: OracleSettings, detail: Mapping[str, Any]) -> OracleSettings:
    """`base` with the `EPISODE_FIELDS` that `detail` names; a bad value raises ValueError, named."""
    given = {k: float(detail[k]) for k in EPISODE_FIELDS if k in detail and detail[k] is not None}
    return replace(base, **given) if given else base


assert set(EPISODE_FIELDS) <= {f.name for f in fields(OracleSettings)}


class OracleUser:
    def __init__(self, settings: OracleSettings, seed: int = 0) -> None:
        self.s = settings
        self.rng = np.random.default_rng(seed)

    def choose(self, ee: np.ndarray, goal: np.ndarray) -> str | None:
        """The key to press now, or None when the goal is reached."""
        err = np.asarray(goal, dtype=np.float64) - np.asarray(ee, dtype=np.float64)
        gains = {name: float(AXES[name] @ err) for name in self.s.axes}
        best = max(gains, key=gains.get)
        if gains[best] <= self.s.tolerance_m:
            return None
        if self.rng.random() < self.s.error_rate:
            wrong = [n for n in self.s.axes if n != best]
            return str(self.rng.choice(wrong)) if wrong else best
        return best

    def burst(self, ee: np.ndarray, goal: np.ndarray, key: str) -> float:
        """How long to hold `key`: long when far, a tap when near."""
        remaining = abs(float(AXES[key] @ (np.asarray(goal) - np.asarray(ee))))
        return float(np.clip(remaining / self.s.expected_speed, self.s.min_burst_s, self.s.burst_s))

    def reaction(self) -> float:
        j = self.s.reaction_jitter
        return float(self.s.reaction_s * self.rng.uniform(1 - j, 1 + j))
