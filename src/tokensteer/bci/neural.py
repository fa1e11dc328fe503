"""`tokensteer bci-neural`: a synthetic neural outlet and the simulated user behind it.

A cosine-tuned Poisson population (the neural-replay generator's: 48 neurons, baselines 5-20 Hz,
depth 8-20 Hz, drifting baselines) fires in bins of 1/rate s, published as the `Spikes` stream
in 10 ms blocks (each sample with its own timestamp).
The user first does a calibration block of center-out reaches (every direction in turn, the cue
stream says which and flags the block), then rests, and reaches when the task program's
markers say so (`reach x y z seconds`, from `tokensteer bci-demo`).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pylsl

from tokensteer_plugin_lsl.outlet import make_outlet
from tokensteer_plugin_neural_replay.generate import GeneratorSettings, firing_rate, intended_velocity, make_tuning

from . import streams


@dataclass(frozen=True)
class NeuralOptions:
    """What the synthetic neural source does."""

    rate_hz: float = 250.0
    """Samples per second of the neural stream (50-1,000): each sample is the counts of one bin."""
    calibration_s: float = 30.0
    """Length of the calibration block (center-out reaches, 1 s rest + 2 s reach each)."""
    seed: int = 0
    speed: float = 1.0
    """The user's peak intended speed (normalized: 1 = full speed)."""
    duration_s: float = 3600.0
    """Stop after this long."""

    def __post_init__(self) -> None:
        if not 50.0 <= self.rate_hz <= 1000.0:
            raise ValueError(f"rate_hz {self.rate_hz} must be within 50-1,000")
        if self.calibration_s < 6.0:
            raise ValueError(f"calibration_s {self.calibration_s} is too short to fit a decoder (>= 6 s)")


class SimulatedUser:
    """The intended velocity at each bin: calibration, then rest, then the task's reaches."""

    def __init__(self, options: NeuralOptions, settings: GeneratorSettings, rng: np.random.Generator) -> None:
        self.s, self.rng = settings, rng
        dirs = list(settings.directions)
        cal: list[tuple[str, float]] = []
        while sum(d for _, d in cal) < options.calibration_s:
            for d in rng.permutation(dirs):
                cal += [("rest", 1.0), (str(d), 2.0)]
        self.calibration, _ = intended_velocity(rng, settings, cal)
        self.plan: list[np.ndarray] = []
        self.i = 0

    def reach(self, reach: streams.Reach) -> None:
        """Start a reach now (replacing whatever is left of the last one)."""
        self.plan = list(intended_velocity(self.rng, self.s, [(reach.direction, reach.seconds)])[0])

    def next(self) -> tuple[np.ndarray, bool]:
        """(intended velocity, in the calibration block) for the next bin."""
        self.i += 1
        if self.i <= len(self.calibration):
            return self.calibration[self.i - 1], True
        return (self.plan.pop(0) if self.plan else np.zeros(3)), False


def run(options: NeuralOptions, report: Callable[[str], None] = print) -> int:
    """Publish until `duration_s`; returns the number of samples sent."""
    settings = GeneratorSettings(seed=options.seed, bin_s=1.0 / options.rate_hz, speed=options.speed)
    rng = np.random.default_rng(options.seed)
    tuning = make_tuning(rng, settings)
    user = SimulatedUser(options, settings, rng)
    block = max(1, int(round(options.rate_hz / 100)))  # pushed in 10 ms blocks, as amplifiers deliver them
    neural = make_outlet(streams.NEURAL, [f"unit{i}" for i in range(settings.n_neurons)], options.rate_hz,
                         stream_type="Spikes", unit="count", chunk=block)
    cue = make_outlet(streams.CUE, ["vx", "vy", "vz", "calibration"], options.rate_hz, stream_type="Cue", chunk=block)
    pending: tuple[list, list, list] = ([], [], [])
    task = _TaskInbox()
    report(f"neural outlet {streams.NEURAL!r}: {settings.n_neurons} units at {options.rate_hz:g} Hz; "
           f"calibration block {len(user.calibration) * settings.bin_s:.0f} s, then reaches on {streams.TASK!r} markers")
    drift = np.zeros(settings.n_neurons)
    step = settings.drift_hz_per_s * np.sqrt(settings.bin_s)
    period, t0, i = settings.bin_s, time.monotonic(), 0
    while time.monotonic() - t0 < options.duration_s:
        for marker in task.poll():
            user.reach(marker)
            report(f"reach {marker.direction.round(3).tolist()} for {marker.seconds} s")
        v, calibrating = user.next()
        drift += rng.normal(0.0, step, settings.n_neurons)
        counts = rng.poisson(firing_rate(tuning, v, drift) * settings.bin_s).astype(np.float32)
        pending[0].append(counts.tolist())
        pending[1].append([float(v[0]), float(v[1]), float(v[2]), float(calibrating)])
        pending[2].append(pylsl.local_clock())
        if len(pending[2]) >= block:
            neural.push_chunk(pending[0], pending[2])
            cue.push_chunk(pending[1], pending[2])
            pending = ([], [], [])
        if i + 1 == len(user.calibration):
            report("calibration block done")
        i += 1
        delay = t0 + i * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return i


class _TaskInbox:
    """The task program's markers, read on a thread of their own (the sample loop never waits)."""

    def __init__(self) -> None:
        self._got: queue.Queue[streams.Reach] = queue.Queue()
        threading.Thread(target=self._read, name="task-markers", daemon=True).start()

    def _read(self) -> None:
        while True:
            found = pylsl.resolve_bypred(f"name='{streams.TASK}'", 1, 2.0)
            if not found:
                continue
            inlet = pylsl.StreamInlet(found[0], recover=False)
            try:
                while True:
                    text, _ = inlet.pull_sample(timeout=1.0)
                    if text is None:
                        continue
                    try:
                        self._got.put(streams.Reach.parse(text[0]))
                    except ValueError:
                        continue  # not a marker this user follows
            except pylsl.util.LostError:
                continue  # the task program went away: look for the next one

    def poll(self) -> list[streams.Reach]:
        out = []
        while not self._got.empty():
            out.append(self._got.get_nowait())
        return out
