"""A trial: one episode of the sim with one steering setting and one simulated user."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from tokensteer_proto.messages import SteeringControl

SCRIPT_USER = "script"
ORACLE_USER = "oracle"
NO_USER = "none"


@dataclass(frozen=True)
class Trial:
    """Everything that decides an episode; `key` names it within its experiment (stable across runs)."""

    key: str
    task: str
    seed: int
    max_steps: int
    instruction: str | None = None
    control: dict[str, Any] = field(default_factory=dict)
    """`SteeringControl` fields for the policy (enabled, window_start, window_width, and whatever
    rule fields the policy's SteeringControl has): passed through as they are."""
    user: dict[str, Any] = field(default_factory=dict)
    """The scripted user's plan for this episode (`EpisodeCommand.detail`): user, script, magnitude."""
    tags: dict[str, Any] = field(default_factory=dict)
    """Condition labels the report groups by (w, b, direction, condition, ...)."""
    keep_traces: int = 0
    """Keep this many of the episode's decode traces (ids, forced mask, entropies) in the record."""

    def __post_init__(self) -> None:
        SteeringControl(stamp=0.0, seq=0, sender="experiment", **self.control)  # a bad field fails here, named

    def describe(self) -> dict[str, Any]:
        return asdict(self)


def steer_script(direction: str, seconds: float, magnitude: float) -> dict[str, Any]:
    """The paper's injection protocol: hold `direction` at `magnitude` m/s for the first `seconds`."""
    return {"user": SCRIPT_USER, "script": f"{seconds} {direction}", "magnitude": magnitude}


def oracle_user(magnitude: float) -> dict[str, Any]:
    """The simulated user: presses keys in bursts toward the task's goal hint at `magnitude` m/s a press."""
    return {"user": ORACLE_USER, "magnitude": magnitude}


def control(enabled: bool = True, b: int = 0, w: int = 2, **rule: Any) -> dict[str, Any]:
    """SteeringControl fields: on/off, window start b and width w, plus any steering-rule fields."""
    return {"enabled": enabled, "window_start": b, "window_width": w, **rule}
