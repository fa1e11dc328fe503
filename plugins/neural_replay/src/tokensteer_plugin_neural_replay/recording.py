"""The decoded-velocity recording format (npz or csv) and its loader/writer.

A recording is a stream of decoded velocities, one row per bin, as a clinical BCI decoder writes
them (e.g. a Kalman-filter cursor decoder). Real recordings in this format drop in unchanged.

npz keys:
    velocity        float (N, D), D = 2 or 3: decoded velocity per bin (required)
    sample_rate_hz  float scalar: bins per second (required unless `t` is given)
    t               float (N,): time of each bin in seconds from the start (optional, increasing)
    units           str: "normalized" (1.0 = the decoder's full speed) or "m/s" (default normalized)
    frame           str: "screen" (x right, y up[, z out]) or "base" (x forward, y left, z up)
    labels          str (N,): optional ground truth per bin, "rest" or a direction name
    intended        float (N, D): optional intended velocity (what the simulated user meant)

csv: `#`-comment header lines `# key=value` for sample_rate_hz, units and frame, then a header
row `t,vx,vy[,vz][,label]` and one row per bin (`t` in seconds).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LABELS = ("rest", "forward", "back", "left", "right", "up", "down")


@dataclass(frozen=True)
class Recording:
    t: np.ndarray
    """(N,) seconds from the start of the recording, non-decreasing."""
    velocity: np.ndarray
    """(N, D) decoded velocity."""
    units: str = "normalized"
    frame: str = "base"
    labels: np.ndarray | None = None
    intended: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = self.velocity.shape[0]
        if self.velocity.ndim != 2 or self.velocity.shape[1] not in (2, 3):
            raise ValueError(f"velocity must be (N, 2) or (N, 3), got {self.velocity.shape}")
        if self.t.shape != (n,) or (n > 1 and np.any(np.diff(self.t) < 0)):
            raise ValueError("t must have one non-decreasing entry per row")
        if not np.all(np.isfinite(self.velocity)):
            raise ValueError("velocity holds NaN or infinity")
        if self.units not in ("normalized", "m/s") or self.frame not in ("screen", "base"):
            raise ValueError(f"bad units {self.units!r} or frame {self.frame!r}")
        if self.labels is not None:
            if self.labels.shape != (n,):
                raise ValueError("labels must have one entry per row")
            unknown = set(self.labels.tolist()) - set(LABELS)
            if unknown:
                raise ValueError(f"unknown labels {sorted(unknown)}; valid: {', '.join(LABELS)}")

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0

    @property
    def sample_rate_hz(self) -> float:
        return float((len(self.t) - 1) / self.duration_s) if self.duration_s > 0 else 0.0


def save(rec: Recording, path: str | Path) -> Path:
    path = Path(path)
    if path.suffix == ".npz":
        extra = {}
        if rec.labels is not None:
            extra["labels"] = rec.labels.astype(str)
        if rec.intended is not None:
            extra["intended"] = rec.intended
        np.savez_compressed(path, t=rec.t, velocity=rec.velocity, sample_rate_hz=rec.sample_rate_hz,
                            units=rec.units, frame=rec.frame, **extra)
    elif path.suffix == ".csv":
        out = io.StringIO()
        out.write(f"# sample_rate_hz={rec.sample_rate_hz}\n# units={rec.units}\n# frame={rec.frame}\n")
        dims = ["vx", "vy", "vz"][: rec.velocity.shape[1]]
        writer = csv.writer(out)
        writer.writerow(["t", *dims] + (["label"] if rec.labels is not None else []))
        for i in range(len(rec.t)):
            row = [f"{rec.t[i]:.6f}", *(f"{x:.6g}" for x in rec.velocity[i])]
            writer.writerow(row + ([rec.labels[i]] if rec.labels is not None else []))
        path.write_text(out.getvalue())
    else:
        raise ValueError(f"{path}: use .npz or .csv")
    return path


def load(path: str | Path) -> Recording:
    """Read a recording; raises ValueError naming what is wrong."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            if "velocity" not in z:
                raise ValueError(f"{path}: no 'velocity' array")
            vel = np.asarray(z["velocity"], dtype=np.float64)
            if "t" in z:
                t = np.asarray(z["t"], dtype=np.float64)
            elif "sample_rate_hz" in z:
                t = np.arange(len(vel)) / float(z["sample_rate_hz"])
            else:
                raise ValueError(f"{path}: needs 't' or 'sample_rate_hz'")
            get = lambda k, d: str(z[k]) if k in z else d  # noqa: E731
            labels = np.asarray(z["labels"]).astype(str) if "labels" in z else None
            intended = np.asarray(z["intended"], dtype=np.float64) if "intended" in z else None
            return Recording(t, vel, get("units", "normalized"), get("frame", "base"), labels, intended)
    if path.suffix == ".csv":
        meta: dict[str, str] = {}
        lines = path.read_text().splitlines()
        body = []
        for line in lines:
            if line.startswith("#"):
                key, _, value = line[1:].strip().partition("=")
                meta[key.strip()] = value.strip()
            elif line.strip():
                body.append(line)
        rows = list(csv.reader(body))
        header, rows = rows[0], rows[1:]
        dims = [c for c in header if c in ("vx", "vy", "vz")]
        if "t" not in header or len(dims) not in (2, 3):
            raise ValueError(f"{path}: header needs t and vx,vy[,vz], got {header}")
        col = {c: i for i, c in enumerate(header)}
        t = np.array([float(r[col["t"]]) for r in rows])
        vel = np.array([[float(r[col[d]]) for d in dims] for r in rows])
        labels = np.array([r[col["label"]] for r in rows]) if "label" in col else None
        return Recording(t, vel, meta.get("units", "normalized"), meta.get("frame", "base"), labels)
    raise ValueError(f"{path}: use .npz or .csv")
