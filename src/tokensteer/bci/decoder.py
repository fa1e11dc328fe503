"""`tokensteer bci-decoder`: fit a Kalman decoder on the calibration block, then decode online.

It reads the neural stream and the cue stream, sums the counts into 20 ms bins (`DECODE_BIN_S`),
fits the decoder by least squares on the bins of the calibration block (the neural-replay
generator's `fit_decoder`: state = velocity, as Wu et al.'s cursor decoder), and from then on
decodes every bin and publishes the velocity as the `Velocity` stream the lsl plugin reads, each
sample stamped with the LSL time of the newest neural sample in its bin.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pylsl

from tokensteer_plugin_lsl.outlet import make_outlet
from tokensteer_plugin_neural_replay.generate import KalmanDecoder, fit_decoder

from . import streams


class DecoderError(RuntimeError):
    """The decoder cannot run: a stream is missing or the calibration block was not seen."""


@dataclass(frozen=True)
class DecoderOptions:
    resolve_timeout_s: float = 60.0
    """How long to wait for the neural and cue streams."""
    min_calibration_s: float = 6.0
    """Refuse to fit on less calibration than this (start the decoder before the neural source)."""
    duration_s: float = 3600.0


class Binner:
    """Sums `per_bin` consecutive samples; yields (counts, mean cue row, newest stamp) per bin."""

    def __init__(self, per_bin: int) -> None:
        self.per_bin = per_bin
        self._counts: list[np.ndarray] = []
        self._cues: list[np.ndarray] = []

    def add(self, counts: np.ndarray, cues: np.ndarray | None, stamps: np.ndarray):
        for i in range(len(counts)):
            self._counts.append(counts[i])
            if cues is not None:
                self._cues.append(cues[i])
            if len(self._counts) == self.per_bin:
                counts_bin, cues_bin = np.sum(self._counts, axis=0), (np.mean(self._cues, axis=0) if self._cues else None)
                self._counts, self._cues = [], []  # before the yield: a caller may stop iterating at any bin
                yield counts_bin, cues_bin, float(stamps[i])


def _inlet(name: str, timeout_s: float) -> pylsl.StreamInlet:
    found = pylsl.resolve_bypred(f"name='{name}'", 1, timeout_s)
    if not found:
        raise DecoderError(f"no LSL stream {name!r} within {timeout_s:.0f} s: is `tokensteer bci-neural` running "
                           f"in the same LSL session (LSLAPICFG)?")
    inlet = pylsl.StreamInlet(found[0], max_buflen=30, recover=False)
    inlet.open_stream(timeout_s)
    return inlet


def calibrate(neural: pylsl.StreamInlet, cue: pylsl.StreamInlet, binner: Binner, options: DecoderOptions,
              report: Callable[[str], None]) -> dict[str, np.ndarray]:
    """Collect the calibration block's bins (cue flag 1) and fit the decoder when it ends."""
    v, y = [], []
    pending_cue: deque[tuple[float, np.ndarray]] = deque()
    seen = False
    while True:
        rows, stamps = neural.pull_chunk(timeout=1.0, max_samples=4096, min_samples=1, as_numpy=True)
        cues, cue_stamps = cue.pull_chunk(timeout=0.0, max_samples=4096, as_numpy=True)
        pending_cue.extend(zip(cue_stamps, cues))
        if not len(stamps):
            continue
        matched = []
        for ts in stamps:  # the source pushes both with the same stamp; wait for the cue if late
            while pending_cue and pending_cue[0][0] < ts - 1e-9:
                pending_cue.popleft()
            if not pending_cue:
                cues2, stamps2 = cue.pull_chunk(timeout=1.0, max_samples=4096, as_numpy=True)
                pending_cue.extend(zip(stamps2, cues2))
            matched.append(pending_cue.popleft()[1] if pending_cue else np.array([0, 0, 0, 0.0]))
        for counts, cue_row, _ in binner.add(np.asarray(rows), np.array(matched), np.asarray(stamps)):
            if cue_row[3] >= 0.5:
                seen = True
                v.append(cue_row[:3])
                y.append(counts)
            elif seen:
                seconds = len(v) * streams.DECODE_BIN_S
                if seconds < options.min_calibration_s:
                    raise DecoderError(f"only {seconds:.1f} s of the calibration block were seen: start the "
                                       f"decoder before `tokensteer bci-neural`")
                report(f"calibration block: {len(v)} bins ({seconds:.0f} s); fitting the Kalman decoder")
                return fit_decoder(np.array(v), np.array(y))


def run(options: DecoderOptions, report: Callable[[str], None] = print) -> int:
    """Calibrate, then decode until `duration_s`; returns the bins decoded."""
    neural = _inlet(streams.NEURAL, options.resolve_timeout_s)
    cue = _inlet(streams.CUE, options.resolve_timeout_s)
    rate = neural.info().nominal_srate()
    per_bin = max(1, int(round(rate * streams.DECODE_BIN_S)))
    report(f"neural stream at {rate:g} Hz: {per_bin} samples a {streams.DECODE_BIN_S * 1e3:.0f} ms bin; waiting "
           f"for the calibration block")
    binner = Binner(per_bin)
    decoder = KalmanDecoder(calibrate(neural, cue, binner, options, report))
    cue.close_stream()
    outlet = make_outlet(streams.DECODED, ["vx", "vy", "vz"], 1.0 / streams.DECODE_BIN_S)
    report(f"decoding: velocity stream {streams.DECODED!r} (vx, vy, vz, normalized, base frame)")
    t0, n = pylsl.local_clock(), 0
    while pylsl.local_clock() - t0 < options.duration_s:
        try:
            rows, stamps = neural.pull_chunk(timeout=1.0, max_samples=4096, min_samples=1, as_numpy=True)
        except pylsl.util.LostError:
            report("the neural stream is gone: decoder stops (the plugin holds the robot still)")
            return n
        for counts, _, stamp in binner.add(np.asarray(rows), None, np.asarray(stamps)):
            outlet.push_sample(decoder.step(counts).tolist(), stamp)
            n += 1
    return n
