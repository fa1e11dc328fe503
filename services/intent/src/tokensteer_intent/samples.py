"""Turn what a plugin yields into a validated `RawIntentSample`, or raise a typed `IntentError`."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pydantic import ValidationError

from tokensteer_proto.errors import IntentError
from tokensteer_proto.messages import DIRECTION_VECTORS, RawIntentSample

from .plugin import IntentInput

_KINDS = ("discrete", "continuous", "release")
_FRAMES = ("base", "screen")
_UNITS = ("m/s", "normalized")

MakeRaw = Callable[..., RawIntentSample]
"""`make(**fields)` -> a stamped RawIntentSample (the service's `message(RawIntentSample, ...)`)."""


class SampleValidator:
    """Checks samples of every source; remembers each source's last stamp to refuse going back."""

    def __init__(self) -> None:
        self._last: dict[str, float] = {}

    def forget(self, source: str) -> None:
        self._last.pop(source, None)

    def check(self, item: object, source: str, make: MakeRaw) -> RawIntentSample:
        """Validate `item` from plugin `source`. Raises IntentError naming what is wrong."""
        if isinstance(item, RawIntentSample):
            if item.source != source:
                raise IntentError(f"{source}: sample claims source {item.source!r}")
            fields = {
                "kind": item.kind, "direction": item.direction, "confidence": item.confidence, "magnitude": item.magnitude,
                "velocity": None if item.velocity is None else tuple(item.velocity.tolist()),
                "frame": item.frame, "units": item.units, "source_stamp": item.source_stamp,
            }
        elif isinstance(item, IntentInput):
            fields = {
                "kind": item.kind, "direction": item.direction, "confidence": item.confidence, "magnitude": item.magnitude,
                "velocity": item.velocity, "frame": item.frame, "units": item.units,
                "source_stamp": item.source_stamp,
            }
        else:
            raise IntentError(f"{source}: yielded a {type(item).__name__}, not an IntentInput")
        self._check_fields(source, fields)
        stamp = float(fields["source_stamp"])
        last = self._last.get(source)
        if last is not None and stamp < last:
            raise IntentError(f"{source}: out-of-order stamp {stamp:.6f} < previous {last:.6f}")
        if fields["velocity"] is not None:
            fields["velocity"] = np.asarray(fields["velocity"], dtype=np.float64)
        try:
            raw = make(source=source, **fields)
        except ValidationError as exc:
            raise IntentError(f"{source}: invalid sample: {exc.errors()[0]['msg']}") from exc
        self._last[source] = stamp
        return raw

    @staticmethod
    def _check_fields(source: str, f: dict) -> None:
        if f["kind"] not in _KINDS:
            raise IntentError(f"{source}: unknown kind {f['kind']!r}; valid: {', '.join(_KINDS)}")
        stamp = f["source_stamp"]
        if not isinstance(stamp, (int, float)) or not math.isfinite(stamp) or stamp < 0:
            raise IntentError(f"{source}: bad source_stamp {stamp!r}")
        conf = f["confidence"]
        if not isinstance(conf, (int, float)) or not math.isfinite(conf) or not 0.0 <= conf <= 1.0:
            raise IntentError(f"{source}: confidence {conf!r} is not in [0, 1]")
        mag = f["magnitude"]
        if mag is not None:
            if f["kind"] != "discrete":
                raise IntentError(f"{source}: a {f['kind']} sample carries no magnitude")
            if not isinstance(mag, (int, float)) or not math.isfinite(mag) or not 0.0 < mag <= 2.0:
                raise IntentError(f"{source}: magnitude {mag!r} m/s is not in (0, 2]")
        if f["kind"] == "discrete":
            if f["direction"] not in DIRECTION_VECTORS:
                raise IntentError(
                    f"{source}: unknown direction {f['direction']!r}; valid: {', '.join(DIRECTION_VECTORS)}"
                )
        elif f["direction"] is not None:
            raise IntentError(f"{source}: a {f['kind']} sample carries no direction")
        if f["kind"] == "continuous":
            try:
                vel = np.asarray(f["velocity"], dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise IntentError(f"{source}: velocity {f['velocity']!r} is not numeric") from exc
            if vel.ndim != 1 or vel.shape[0] not in (2, 3):
                raise IntentError(f"{source}: velocity must be 2-D or 3-D, got shape {vel.shape}")
            if not np.all(np.isfinite(vel)):
                raise IntentError(f"{source}: velocity {vel.tolist()} is not finite")
        elif f["velocity"] is not None:
            raise IntentError(f"{source}: a {f['kind']} sample carries no velocity")
        if f["frame"] not in _FRAMES:
            raise IntentError(f"{source}: unknown frame {f['frame']!r}; valid: {', '.join(_FRAMES)}")
        if f["units"] not in _UNITS:
            raise IntentError(f"{source}: unknown units {f['units']!r}; valid: {', '.join(_UNITS)}")
