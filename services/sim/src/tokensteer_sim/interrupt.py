"""When to cut an open-loop chunk short: the steering command started, changed or was released.

Interactive steering wants a key press to act at once, not after the rest of the open-loop chunk
(DROID executes 8 of 10 actions: up to 533 ms). The sim watches what the policy acts on —
SteeringTokens and SteeringRelease from the kinematics service — and asks for a fresh chunk as
soon as the command they carry changes. Kinematics re-sends the same command at its publish rate
from fresh robot state; such a repeat changes nothing. Pure logic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tokensteer_proto.messages import SteeringRelease, SteeringTokens

Command = tuple[str | None, tuple[float, ...], float]


def command_of(tokens: SteeringTokens) -> Command:
    """What the tokens ask for: direction, unit vector and speed (rounded: a re-send is the same)."""
    return tokens.direction, tuple(np.round(tokens.vector, 3).tolist()), round(float(tokens.magnitude), 3)


@dataclass
class SteeringWatch:
    """The steering command in force, as seen by the sim. `tokens()`/`release()` return True when
    the running chunk should be dropped and a new one asked for."""

    command: Command | None = None
    expires: float = 0.0
    """Expiry of the newest tokens (the sender's clock): tokens made after it resume a lapsed steering."""

    def tokens(self, msg: SteeringTokens) -> bool:
        cmd = command_of(msg)
        # a new command, or steering resumes after it lapsed: judged on the sender's stamps, never on
        # when the sim got round to it (a sim that was busy for a moment must not see a lapse)
        changed = cmd != self.command or msg.stamp > self.expires
        self.command, self.expires = cmd, msg.expires
        return changed

    def release(self, msg: SteeringRelease) -> bool:
        changed = self.command is not None
        self.command, self.expires = None, 0.0
        return changed

    def reset(self) -> None:
        """A new episode: no command is in force."""
        self.command, self.expires = None, 0.0
