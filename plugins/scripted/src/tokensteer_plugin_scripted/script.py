"""Timed direction scripts: parse, and step through them.

Text format, one step per line (`#` starts a comment), or the same steps comma-separated inline:

    # seconds  what
    1.0  rest        # no steering (a release is sent at the start of the step)
    2.5  left        # hold left for 2.5 s (re-sent at the plugin's rate)
    0.5  up:0.8      # optional confidence after a colon

Inline: `"1.0 rest, 2.5 left, 0.5 up:0.8"`. Directions: forward, back, left, right, up, down.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tokensteer_proto.messages import DIRECTION_VECTORS

DIRECTIONS = tuple(DIRECTION_VECTORS)


@dataclass(frozen=True)
class Step:
    duration_s: float
    direction: str | None
    """None = rest."""
    confidence: float = 1.0


def parse(text: str) -> list[Step]:
    """Parse a script; raises ValueError naming the bad line."""
    steps = []
    chunks = text.replace(",", "\n").splitlines()
    for n, line in enumerate(chunks, 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise ValueError(f"step {n}: expected '<seconds> <direction|rest>', got {line!r}")
        try:
            duration = float(parts[0])
        except ValueError:
            raise ValueError(f"step {n}: {parts[0]!r} is not a number of seconds") from None
        if not 0.0 < duration < 3600.0:
            raise ValueError(f"step {n}: duration {duration} must be in (0, 3600) s")
        what, _, conf = parts[1].partition(":")
        if what != "rest" and what not in DIRECTIONS:
            raise ValueError(f"step {n}: unknown direction {what!r}; valid: rest, {', '.join(DIRECTIONS)}")
        confidence = float(conf) if conf else 1.0
        if not 0.0 <= confidence <= 1.0:
            raise ValueError(f"step {n}: confidence {confidence} not in [0, 1]")
        steps.append(Step(duration, None if what == "rest" else what, confidence))
    if not steps:
        raise ValueError("the script has no steps")
    return steps


def read(path_or_text: str) -> list[Step]:
    path = Path(path_or_text)
    if "\n" not in path_or_text and "," not in path_or_text and path.suffix and path.exists():
        return parse(path.read_text())
    return parse(path_or_text)


def at(steps: list[Step], t: float) -> tuple[int, Step] | None:
    """The step running `t` s after the start, or None after the end."""
    start = 0.0
    for i, step in enumerate(steps):
        if t < start + step.duration_s:
            return i, step
        start += step.duration_s
    return None
