"""The lsl plugin's options, parsed and checked once (no I/O)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .channels import ChannelMap
from .stream import StreamQuery

FRAMES = ("base", "screen")
UNITS = ("normalized", "m/s")


def _float(options: Mapping[str, Any], key: str, default: float | None, lo: float = 0.0) -> float | None:
    value = options.get(key, default)
    if value is None or value == "":
        return None
    number = float(value)
    if not number >= lo or number != number or number == float("inf"):
        raise ValueError(f"{key} = {value!r} must be a finite number >= {lo}")
    return number


@dataclass(frozen=True)
class LslSettings:
    """Options (`TOKENSTEER_PLUGIN_OPTIONS__LSL__<OPTION>`); see the plugin's docstring."""

    query: StreamQuery
    channels: ChannelMap
    frame: str = "base"
    units: str = "normalized"
    scale: float = 1.0
    gate_threshold: float = 0.5
    resolve_timeout_s: float = 5.0
    retry_s: float = 1.0
    stall_s: float | None = None
    max_future_s: float = 0.1
    max_age_s: float = 0.5
    buffer_s: int = 10
    stats_s: float = 10.0
    max_rate_hz: float = 50.0
    """At most this many intent samples a second: each is the mean of the sound samples since the
    previous one, sent as soon as the newest is 1/max_rate_hz past it (so a 1 kHz decoder feeds the
    filter at 50 Hz, the usual BCI decoding rate, and nothing waits for a bin to fill); 0 sends
    every sample on."""

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> LslSettings:
        """Raises ValueError naming the bad option."""
        frame = str(options.get("frame", "base"))
        units = str(options.get("units", "normalized"))
        if frame not in FRAMES:
            raise ValueError(f"frame {frame!r}; valid: {', '.join(FRAMES)}")
        if units not in UNITS:
            raise ValueError(f"units {units!r}; valid: {', '.join(UNITS)}")
        scale = float(options.get("scale", 1.0))
        if not (scale == scale and abs(scale) != float("inf") and scale != 0.0):
            raise ValueError(f"scale {scale!r} must be finite and non-zero")
        buffer_s = int(options.get("buffer_s", 10))
        if buffer_s < 1:
            raise ValueError(f"buffer_s {buffer_s} must be at least 1")
        return cls(
            query=StreamQuery.from_options(options), channels=ChannelMap.from_options(options), frame=frame,
            units=units, scale=scale, gate_threshold=_float(options, "gate_threshold", 0.5),
            resolve_timeout_s=_float(options, "resolve_timeout_s", 5.0), retry_s=_float(options, "retry_s", 1.0, 0.01),
            stall_s=_float(options, "stall_s", None, 0.001), max_future_s=_float(options, "max_future_s", 0.1),
            max_age_s=_float(options, "max_age_s", 0.5, 0.001), buffer_s=buffer_s,
            stats_s=_float(options, "stats_s", 10.0, 0.1), max_rate_hz=_float(options, "max_rate_hz", 50.0),
        )

    def stall_for(self, nominal_rate_hz: float) -> float:
        """Silence after which the stream counts as stalled: `stall_s`, else five sample periods
        (at least 0.1 s), else 1 s for an irregular stream."""
        if self.stall_s is not None:
            return self.stall_s
        return max(0.1, 5.0 / nominal_rate_hz) if nominal_rate_hz > 0 else 1.0
