"""Which channel of an LSL stream is x, y, z (and the optional gate, confidence and counter).

A channel is named by its index (`0`) or its label (`vx`, from the stream's
`desc/channels/channel/label`), with a leading `-` to flip its sign (`-1`: a cursor's y that
points down). `ChannelMap` holds what the settings ask for; `resolve()` checks it against a
stream's channel count, format and labels and returns the indices, or raises `StreamFormatError`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

ROLES = ("x", "y", "z", "gate", "confidence", "counter")
NUMERIC_FORMATS = ("float32", "double64", "int8", "int16", "int32", "int64")
"""Channel formats a velocity can come in (string streams are refused)."""


class StreamFormatError(ValueError):
    """The stream cannot be read as a velocity: wrong channel count, format or labels."""


@dataclass(frozen=True)
class Channel:
    """One setting: a channel index or label, maybe sign-flipped."""

    ref: int | str
    sign: float = 1.0

    @classmethod
    def parse(cls, role: str, value: Any) -> Channel | None:
        """`2`, `"2"`, `"vx"`, `"-1"`, `"-vy"`; None or "" for no channel."""
        if value is None or (isinstance(value, str) and not value.strip()):
            return None
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise ValueError(f"channel for {role} must be an index or a label, got {value!r}")
        text = str(value).strip()
        sign = -1.0 if text.startswith("-") else 1.0
        text = text.lstrip("-+").strip()
        if not text:
            raise ValueError(f"channel for {role} is empty")
        ref: int | str = int(text) if text.isdigit() else text
        return cls(ref, sign)


@dataclass(frozen=True)
class ChannelMap:
    """What the settings ask for: a channel per role (x and y required)."""

    x: Channel
    y: Channel
    z: Channel | None = None
    gate: Channel | None = None
    confidence: Channel | None = None
    counter: Channel | None = None
    channel_count: int | None = None
    """If set, the stream must have exactly this many channels."""

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> ChannelMap:
        """Parse plugin options (x defaults to channel 0, y to 1). Raises ValueError."""
        parsed = {role: Channel.parse(role, options.get(role)) for role in ROLES}
        parsed["x"] = parsed["x"] or Channel(0)
        parsed["y"] = parsed["y"] or Channel(1)
        count = options.get("channel_count")
        count = None if count in (None, "") else int(count)
        if count is not None and count < 2:
            raise ValueError(f"channel_count {count} must be at least 2")
        for role in ("gate", "confidence", "counter"):
            if parsed[role] is not None and parsed[role].sign < 0:
                raise ValueError(f"the {role} channel cannot be sign-flipped")
        return cls(channel_count=count, **parsed)

    def resolve(self, channel_count: int, channel_format: str, labels: Sequence[str | None]) -> ResolvedMap:
        """Indices for a stream with this many channels, this format and these labels."""
        if channel_format not in NUMERIC_FORMATS:
            raise StreamFormatError(f"channel format {channel_format!r} is not numeric; a velocity needs one of "
                                    f"{', '.join(NUMERIC_FORMATS)}")
        if self.channel_count is not None and channel_count != self.channel_count:
            raise StreamFormatError(f"the stream has {channel_count} channels, the settings say {self.channel_count}")
        index: dict[str, int] = {}
        for role in ROLES:
            ch: Channel | None = getattr(self, role)
            if ch is None:
                continue
            if isinstance(ch.ref, int):
                if ch.ref >= channel_count:
                    raise StreamFormatError(f"{role} is channel {ch.ref}, but the stream has {channel_count} "
                                            f"channels (0-{channel_count - 1})")
                index[role] = ch.ref
            else:
                if ch.ref not in labels:
                    known = ", ".join(str(label) for label in labels if label) or "none"
                    raise StreamFormatError(f"{role} is the channel labelled {ch.ref!r}; the stream's labels: {known}")
                index[role] = list(labels).index(ch.ref)
        taken: dict[int, str] = {}
        for role, i in index.items():
            if i in taken:
                raise StreamFormatError(f"channel {i} is both {taken[i]} and {role}")
            taken[i] = role
        axes = [index["x"], index["y"]] + ([index["z"]] if "z" in index else [])
        signs = [self.x.sign, self.y.sign] + ([self.z.sign] if self.z is not None else [])
        return ResolvedMap(np.array(axes), np.array(signs), index.get("gate"), index.get("confidence"),
                           index.get("counter"), channel_count)


@dataclass(frozen=True)
class ResolvedMap:
    """Channel indices in one concrete stream."""

    axes: np.ndarray
    """Indices of x, y (and z)."""
    signs: np.ndarray
    gate: int | None
    confidence: int | None
    counter: int | None
    channel_count: int

    def velocity(self, rows: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """(N, 2|3) velocities of an (N, channels) chunk."""
        return rows[:, self.axes].astype(np.float64) * self.signs * scale
