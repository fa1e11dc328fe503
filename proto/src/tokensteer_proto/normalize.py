"""Action normalisation, part of the action-token contract: the policy normalises its actions
this way before FAST, and the kinematics service must normalise steering chunks identically.

- quantile: y = (x - q01) / (q99 - q01) * 2 - 1, clipped to [-1, 1] (openpi's DROID model);
- mean_std: y = (x - mean) / (std + 1e-8) (LeRobot's default);
- identity: y = x.
Zero-width quantile ranges use a 1e-8 width, as LeRobot does. Clipping is on by default for
quantile (a FAST alphabet covers [-1, 1]); `unnormalize` is the exact inverse inside the range.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from .errors import SpecMismatchError
from .messages import NormStats, PolicySpec

EPS = 1e-8
Mode = Literal["quantile", "mean_std", "identity"]


class Normalizer:
    """Per-dimension normaliser for (..., D) arrays, built from `NormStats`."""

    def __init__(self, mode: Mode, stats: NormStats, action_dim: int, *, clip: bool = True) -> None:
        self.mode = mode
        self.action_dim = int(action_dim)
        self.clip = clip
        if mode == "quantile":
            lo, hi = self._need(stats, "q01"), self._need(stats, "q99")
            if np.any(hi < lo):
                raise SpecMismatchError("quantile stats have q99 < q01")
            width = hi - lo
            self._offset, self._scale = lo, np.where(width == 0, EPS, width) / 2.0
            self._shift = 1.0
        elif mode == "mean_std":
            mean, std = self._need(stats, "mean"), self._need(stats, "std")
            if np.any(std < 0):
                raise SpecMismatchError("mean_std stats have a negative std")
            self._offset, self._scale, self._shift = mean, std + EPS, 0.0
        elif mode == "identity":
            self._offset, self._scale, self._shift = np.zeros(action_dim), np.ones(action_dim), 0.0
        else:
            raise SpecMismatchError(f"unknown normalisation {mode!r}; known: quantile, mean_std, identity")

    def _need(self, stats: NormStats, name: str) -> np.ndarray:
        arr = getattr(stats, name)
        if arr is None or arr.shape != (self.action_dim,):
            raise SpecMismatchError(f"{self.mode} normalisation needs stats.{name} of length {self.action_dim}")
        return np.asarray(arr, dtype=np.float64)

    @classmethod
    def from_spec(cls, spec: PolicySpec, *, clip: bool = True) -> Normalizer:
        """The normaliser a policy spec declares."""
        return cls(spec.normalization, spec.stats, spec.action_dim, clip=clip)

    def _check(self, x: np.ndarray) -> np.ndarray:
        arr = np.asarray(x, dtype=np.float64)
        if arr.ndim < 1 or arr.shape[-1] != self.action_dim:
            raise SpecMismatchError(f"array of shape {arr.shape} does not end in action_dim {self.action_dim}")
        return arr

    def normalize(self, x: np.ndarray, clip: bool | None = None) -> np.ndarray:
        """Raw actions -> normalised actions (quantile: clipped to [-1, 1] when `clip`, which
        defaults to the normaliser's own setting)."""
        y = (self._check(x) - self._offset) / self._scale - self._shift
        if (self.clip if clip is None else clip) and self.mode == "quantile":
            y = np.clip(y, -1.0, 1.0)
        return y

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        """Normalised actions -> raw actions."""
        return (self._check(y) + self._shift) * self._scale + self._offset

    def clipped(self, x: np.ndarray) -> np.ndarray:
        """Boolean mask of entries `normalize` would clip (outside [q01, q99] for quantile)."""
        if self.mode != "quantile":
            return np.zeros(np.shape(x), dtype=bool)
        y = (self._check(x) - self._offset) / self._scale - self._shift
        return (y < -1.0) | (y > 1.0)


def quantile_stats(x: np.ndarray, *, gripper: int | None = None) -> dict[str, np.ndarray]:
    """Per-dimension statistics of samples `x` (N, D) for quantile normalisation: `q01`, `q99`
    (and `mean`, `std`, `min`, `max`, for reference). With `gripper` (a dimension index), that
    dimension's quantiles are pinned to 0 and 1, so open and closed normalise to exactly -1 and +1
    whatever the data's mix of the two."""
    x = np.asarray(x)
    if x.ndim != 2 or not len(x):
        raise SpecMismatchError(f"quantile statistics need samples of shape (N, D), got {x.shape}")
    out = {"q01": np.quantile(x, 0.01, axis=0), "q99": np.quantile(x, 0.99, axis=0), "mean": x.mean(axis=0),
           "std": x.std(axis=0), "min": x.min(axis=0), "max": x.max(axis=0)}
    if gripper is not None:
        out["q01"][gripper], out["q99"][gripper] = 0.0, 1.0
    return out
