"""The LSL streams of the BCI demo, and the task markers its programs exchange."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SESSION = "tokensteer-bci-demo"
"""The LSL session the demo's three programs share (on loopback, see tokensteer_plugin_lsl.loopback)."""
NEURAL = "tokensteer-neural"
"""Spike counts per sample bin, one channel per neuron (type `Spikes`)."""
CUE = "tokensteer-cue"
"""What the task cues the user to do: intended vx, vy, vz and `calibration` (1 during the calibration block)."""
DECODED = "tokensteer-decoded-velocity"
"""The decoder's output: vx, vy, vz in normalized units (1 = full speed), base frame (type `Velocity`)."""
TASK = "tokensteer-task"
"""Markers from the task program (the demo) to the user: `reach x y z seconds` (type `Markers`)."""
DECODE_BIN_S = 0.02
"""The decoder's bin: 20 ms (50 Hz), as intracortical cursor decoders commonly run."""


@dataclass(frozen=True)
class Reach:
    """A task marker: reach along `direction` (unit, base frame) for `seconds`."""

    direction: np.ndarray
    seconds: float

    def marker(self) -> str:
        x, y, z = (float(c) for c in self.direction)
        return f"reach {x:.6f} {y:.6f} {z:.6f} {self.seconds:.3f}"

    @classmethod
    def parse(cls, text: str) -> Reach:
        """Raises ValueError for anything but `reach x y z seconds` with a non-zero direction."""
        parts = text.split()
        if len(parts) != 5 or parts[0] != "reach":
            raise ValueError(f"not a reach marker: {text!r}")
        v = np.array([float(p) for p in parts[1:4]])
        seconds = float(parts[4])
        if not (np.all(np.isfinite(v)) and np.linalg.norm(v) > 1e-9 and 0.0 < seconds <= 60.0):
            raise ValueError(f"bad reach marker: {text!r}")
        return cls(v / np.linalg.norm(v), seconds)


def heading(degrees: float, elevation_deg: float = 0.0) -> np.ndarray:
    """A unit vector `degrees` from forward toward left (and `elevation_deg` up), base frame."""
    a, e = np.radians(degrees), np.radians(elevation_deg)
    return np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
