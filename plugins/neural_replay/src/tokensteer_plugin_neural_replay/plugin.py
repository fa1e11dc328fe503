"""The neural_replay intent plugin."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator, Mapping
from typing import Any

from tokensteer_intent.errors import PluginError
from tokensteer_intent.plugin import IntentInput, PluginContext

from .generate import GeneratorSettings, generate
from .recording import Recording, load


def _flag(value: Any) -> bool:
    return value if isinstance(value, bool) else str(value).strip().lower() in ("1", "true", "yes", "on")


class NeuralReplayPlugin:
    """Replays a decoded-velocity recording (npz/csv, see `recording.py`) as continuous samples.

    Options:
        path        recording file (.npz or .csv); without it a recording is generated
        speed       1.0 = real time (default); 4 = four times faster; 0 = as fast as possible
        loop        replay again from the start at the end (default false)
        seed        generator seed when no path is given (default 0)
        reaches     generator: number of reaches (default 12)
        calibration_s  generator: length of the decoder calibration block (default 90)

    Stamps: at speed 1 each sample is stamped with the wall-clock time it is sent; at any other
    speed with the recording's own clock (start time + recording time), so the filter sees the
    recorded dynamics. After the last sample (without loop) a release is sent.
    """

    SELFTEST_OPTIONS = {"speed": 0, "reaches": 1, "calibration_s": 12}

    def __init__(self, options: Mapping[str, Any]) -> None:
        self.path = options.get("path")
        self.speed = float(options.get("speed", 1.0))
        self.loop = _flag(options.get("loop", False))
        self.seed = int(options.get("seed", 0))
        self.reaches = int(options.get("reaches", 12))
        self.calibration_s = float(options.get("calibration_s", 90.0))
        if self.speed < 0:
            raise ValueError(f"speed {self.speed} must be >= 0")
        self.recording: Recording | None = None
        self._closed = threading.Event()

    def start(self, context: PluginContext) -> None:
        self.context = context
        try:
            if self.path:
                self.recording = load(self.path)
            else:
                settings = GeneratorSettings(seed=self.seed, calibration_s=self.calibration_s)
                self.recording = generate(settings, n_reaches=self.reaches)
        except (OSError, ValueError) as exc:
            raise PluginError(context.name, f"cannot read recording {self.path}: {exc}") from exc
        context.log.info("recording ready", extra={
            "path": str(self.path), "rows": len(self.recording.t), "duration_s": self.recording.duration_s,
        })

    def _wait_until(self, deadline: float) -> bool:
        """Sleep until wall time `deadline`; False if closed meanwhile."""
        delay = deadline - time.time()
        if delay > 0:
            return not self._closed.wait(delay)
        return not self._closed.is_set()

    def samples(self) -> Iterator[IntentInput]:
        rec = self.recording
        if rec is None or len(rec.t) == 0:
            return
        period = 1.0 / rec.sample_rate_hz if rec.sample_rate_hz > 0 else 0.02
        t0 = time.time()
        offset = 0.0
        while not self._closed.is_set():
            for i in range(len(rec.t)):
                t_rec = offset + float(rec.t[i] - rec.t[0])
                if self.speed > 0 and not self._wait_until(t0 + t_rec / self.speed):
                    return
                if self._closed.is_set():
                    return
                stamp = time.time() if self.speed == 1.0 else t0 + t_rec
                yield IntentInput.continuous(rec.velocity[i], stamp, frame=rec.frame, units=rec.units)
            if not self.loop:
                yield IntentInput.release(time.time() if self.speed == 1.0 else t0 + offset + rec.duration_s + period)
                return
            offset += rec.duration_s + period

    def close(self) -> None:
        self._closed.set()
