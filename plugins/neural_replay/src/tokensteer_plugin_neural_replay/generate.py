"""Make realistic decoded-velocity recordings without any real data.

The chain a clinical intracortical BCI has, simulated end to end:
1. a simulated user alternates rest and reaches toward targets along the six directions; while
   reaching, the intended velocity points at the target (with a little wobble), ramps up and down
   smoothly, and slows near the target;
2. a population of cosine-tuned neurons fires Poisson spikes, binned at 20 ms (50 Hz):
   rate_i = baseline_i + depth_i * (pd_i . v_intended), baselines drifting slowly (nonstationarity);
3. a linear-Gaussian Kalman filter (state = velocity) is fitted on a calibration block of
   center-out reaches (least squares, like the Wu et al. decoder) and then decodes the test block.
The decoded velocity therefore has what a real decoder's output has: noise, lag and bias.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from tokensteer_proto.messages import DIRECTION_VECTORS

from .recording import Recording

DIRS = DIRECTION_VECTORS


@dataclass(frozen=True)
class GeneratorSettings:
    seed: int = 0
    bin_s: float = 0.02
    """20 ms bins (50 Hz), as BCI decoders commonly run."""
    n_neurons: int = 48
    baseline_hz: tuple[float, float] = (5.0, 20.0)
    depth_hz: tuple[float, float] = (8.0, 20.0)
    """Modulation per unit of intended speed."""
    drift_hz_per_s: float = 0.05
    """Random-walk rate of each baseline (Hz per sqrt(s)): the decoder's bias grows with time."""
    speed: float = 1.0
    """Peak intended speed (normalized units)."""
    ramp_s: float = 0.25
    wobble: float = 0.15
    """Std of the user's directional wobble (fraction of speed)."""
    calibration_s: float = 90.0
    reach_s: tuple[float, float] = (4.0, 6.0)
    rest_s: tuple[float, float] = (4.0, 7.0)
    directions: tuple[str, ...] = tuple(DIRS)


def intended_velocity(rng: np.random.Generator, s: GeneratorSettings,
                      segments: list[tuple[str | np.ndarray, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Intended velocity (N, 3) and label per bin of `s.bin_s`, for (label, duration) segments: a
    label is `rest`, a direction name, or a unit 3-vector (a reach along it, labelled `reach`)."""
    vel, labels = [], []
    wob = np.zeros(3)
    alpha = np.exp(-s.bin_s / 0.3)
    for label, duration in segments:
        n = max(1, int(round(duration / s.bin_s)))
        for k in range(n):
            wob = alpha * wob + np.sqrt(1 - alpha**2) * rng.normal(0.0, s.wobble, 3)
            if isinstance(label, str) and label == "rest":
                vel.append(np.zeros(3))
            else:
                t, left = k * s.bin_s, (n - k) * s.bin_s
                envelope = min(1.0, t / s.ramp_s, left / s.ramp_s)
                envelope = envelope * envelope * (3 - 2 * envelope)  # smoothstep
                # target-directed: the target lies ahead along the direction; aim = unit + wobble
                aim = (np.asarray(DIRS[label]) if isinstance(label, str) else np.asarray(label, dtype=float)) + wob
                vel.append(s.speed * envelope * aim / np.linalg.norm(aim))
            labels.append(label if isinstance(label, str) else "reach")
    return np.array(vel), np.array(labels)


def make_tuning(rng: np.random.Generator, s: GeneratorSettings) -> dict[str, np.ndarray]:
    """A cosine-tuned population: baseline and depth (Hz) and a unit preferred direction per neuron."""
    tuning = {
        "baseline": rng.uniform(*s.baseline_hz, s.n_neurons),
        "depth": rng.uniform(*s.depth_hz, s.n_neurons),
    }
    pd = rng.normal(size=(s.n_neurons, 3))
    tuning["pd"] = pd / np.linalg.norm(pd, axis=1, keepdims=True)
    return tuning


def firing_rate(tuning: dict[str, np.ndarray], v: np.ndarray, drift: np.ndarray | float = 0.0) -> np.ndarray:
    """rate_i = baseline_i + drift_i + depth_i * (pd_i . v), in Hz, never negative (v: (..., 3))."""
    return np.clip(tuning["baseline"] + drift + (v @ tuning["pd"].T) * tuning["depth"], 0.0, None)


def _spikes(rng: np.random.Generator, s: GeneratorSettings, v: np.ndarray, tuning: dict) -> np.ndarray:
    n = len(v)
    drift = np.cumsum(rng.normal(0.0, s.drift_hz_per_s * np.sqrt(s.bin_s), (n, s.n_neurons)), axis=0)
    return rng.poisson(firing_rate(tuning, v, drift) * s.bin_s).astype(np.float64)


def fit_decoder(v: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
    """Least-squares fit of the Kalman decoder: x' = A x + w (W), y - mu = H x + q (Q)."""
    mu = y.mean(axis=0)
    yc = y - mu
    x0, x1 = v[:-1], v[1:]
    A = np.linalg.lstsq(x0, x1, rcond=None)[0].T
    W = np.cov((x1 - x0 @ A.T).T) + 1e-6 * np.eye(3)
    H = np.linalg.lstsq(v, yc, rcond=None)[0].T
    Q = np.cov((yc - v @ H.T).T) + 1e-6 * np.eye(y.shape[1])
    return {"A": A, "W": W, "H": H, "Q": Q, "mu": mu}


class KalmanDecoder:
    """The fitted Kalman decoder (filterpy), one bin of counts at a time (online, as a lab runs it)."""

    def __init__(self, params: dict[str, np.ndarray]) -> None:
        self.mu = params["mu"]
        self.kf = KalmanFilter(dim_x=3, dim_z=len(self.mu))
        self.kf.F, self.kf.Q, self.kf.H, self.kf.R = params["A"], params["W"], params["H"], params["Q"]
        self.kf.x, self.kf.P = np.zeros((3, 1)), np.eye(3) * 0.1

    def step(self, counts: np.ndarray) -> np.ndarray:
        """The decoded velocity after one bin's counts (the same bin width as the fit's)."""
        self.kf.predict()
        self.kf.update((np.asarray(counts, dtype=np.float64) - self.mu).reshape(-1, 1))
        return self.kf.x[:, 0].copy()


def decode(params: dict[str, np.ndarray], y: np.ndarray) -> np.ndarray:
    """Run the fitted Kalman decoder over binned counts."""
    decoder = KalmanDecoder(params)
    return np.array([decoder.step(counts) for counts in y]).reshape(len(y), 3)


def generate(
    settings: GeneratorSettings = GeneratorSettings(),
    n_reaches: int = 12,
    rest_s_total: float | None = None,
    dims: int = 3,
) -> Recording:
    """A test block of alternating rest and reaches (starting and ending at rest), decoded.

    `rest_s_total` stretches the rest segments so that they add up to at least that long.
    `dims=2` keeps x/y only (a 2-D cursor, frame "base"); reaches are then planar.
    """
    s = settings
    rng = np.random.default_rng(s.seed)
    tuning = make_tuning(rng, s)
    dirs = [d for d in s.directions if dims == 3 or DIRS[d][2] == 0.0]

    # calibration: center-out reaches, every direction in turn, short rests
    cal: list[tuple[str, float]] = []
    while sum(d for _, d in cal) < s.calibration_s:
        for d in rng.permutation(dirs):
            cal += [("rest", 1.0), (str(d), 2.0)]
    v_cal, _ = intended_velocity(rng, s, cal)
    y_cal = _spikes(rng, s, v_cal, tuning)
    params = fit_decoder(v_cal, y_cal)

    rests = rng.uniform(*s.rest_s, n_reaches + 1)
    if rest_s_total is not None and rests.sum() < rest_s_total:
        rests *= rest_s_total / rests.sum()
    test: list[tuple[str, float]] = []
    for i in range(n_reaches):
        test += [("rest", float(rests[i])), (dirs[int(rng.integers(len(dirs)))], float(rng.uniform(*s.reach_s)))]
    test.append(("rest", float(rests[-1])))
    v_test, labels = intended_velocity(rng, s, test)
    decoded = decode(params, _spikes(rng, s, v_test, tuning))
    t = np.arange(len(v_test)) * s.bin_s
    return Recording(t, decoded[:, :dims], "normalized", "base", labels, v_test[:, :dims])
