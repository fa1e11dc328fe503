"""Synthetic kinematics data for tests and benchmarks: reachable poses, steering chunks, a fitted spec.

Test data, not service code (a real policy publishes its own spec): importable by the tests
(`pythonpath` in pyproject.toml) and by the benchmarks (which put `tests/support` on their path).
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np

from tokensteer_proto import fast, robot
from tokensteer_proto.messages import NormStats, PolicySpec
from tokensteer_proto.normalize import Normalizer, quantile_stats

from tokensteer_kinematics.model import PandaModel, default_model
from tokensteer_kinematics.steering import Limits, joint_velocity

WORKSPACE_LOW = np.array([0.30, -0.35, 0.10])
WORKSPACE_HIGH = np.array([0.70, 0.35, 0.55])
"""Tool-point box (base frame, m) in front of the robot where random test poses are drawn."""


def random_reachable_q(rng: np.random.Generator, n: int, *, model: PandaModel | None = None,
                       spread: float = 0.5, margin: float = 0.3, min_sigma: float = 0.1) -> np.ndarray:
    """(n, 7) joint configurations near HOME_Q: inside limits by `margin`, tool point inside the
    workspace box, smallest Jacobian singular value above `min_sigma` (well away from singularities)."""
    model = model or default_model()
    out: list[np.ndarray] = []
    while len(out) < n:
        q = robot.HOME_Q + rng.uniform(-spread, spread, size=7)
        if not model.within_limits(q, margin):
            continue
        p = model.tool_position(q)
        if np.any(p < WORKSPACE_LOW) or np.any(p > WORKSPACE_HIGH):
            continue
        if np.linalg.svd(model.jacobian(q), compute_uv=False)[-1] < min_sigma:
            continue
        out.append(q)
    return np.array(out)


def steering_raw_chunks(rng: np.random.Generator, n: int, horizon: int = 10, *, max_speed: float = 1.0) -> np.ndarray:
    """(n, H, 8) raw steering chunks: random poses, random unit directions, speeds in (0.1, max_speed)."""
    model = default_model()
    qs = random_reachable_q(rng, n, model=model)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    speeds = rng.uniform(0.1, max_speed, size=n)
    grip = rng.integers(0, 2, size=n).astype(float)
    horizon_s = horizon / robot.CONTROL_HZ
    rows = [np.append(joint_velocity(model, q, s * d, horizon_s, Limits()), g) for q, d, s, g in zip(qs, dirs, speeds, grip)]
    return np.repeat(np.array(rows)[:, None, :], horizon, axis=1)


def smooth_raw_chunks(rng: np.random.Generator, n: int, horizon: int = 10, *, max_speed: float = 1.0) -> np.ndarray:
    """(n, H, 8) policy-like chunks: steering velocities that drift smoothly over the horizon."""
    base = steering_raw_chunks(rng, n, horizon, max_speed=max_speed)
    t = (np.arange(horizon) + 0.5) / horizon
    wiggle = rng.normal(scale=0.15, size=(n, 1, 8)) * np.cos(np.pi * t)[None, :, None]
    wiggle += rng.normal(scale=0.05, size=(n, 1, 8)) * np.cos(2 * np.pi * t)[None, :, None]
    wiggle[..., 7] = 0.0
    return base + wiggle


def synthetic_policy_spec(seed: int = 0, n: int = 1500, *, data: Literal["steering", "smooth"] = "smooth",
                          vocab_size: int = 1024, scale: float = 10.0, sender: str = "synthetic",
                          spec_version: str = "synthetic-1") -> PolicySpec:
    """A quantile-normalised PolicySpec whose stats and FAST tokenizer are fitted on synthetic chunks."""
    rng = np.random.default_rng(seed)
    make = steering_raw_chunks if data == "steering" else smooth_raw_chunks
    raw = make(rng, n, 10)
    q = quantile_stats(raw.reshape(-1, raw.shape[-1]), gripper=7)
    stats = NormStats(q01=q["q01"], q99=q["q99"])
    norm = Normalizer("quantile", stats, 8)
    tok = fast.FastTokenizer.fit(norm.normalize(raw), scale=scale, vocab_size=vocab_size)
    return PolicySpec(stamp=time.time(), seq=0, sender=sender, spec_version=spec_version, horizon=10, action_dim=8,
                      control_hz=robot.CONTROL_HZ, normalization="quantile", stats=stats,
                      tokenizer_files=tok.to_blob())


__all__ = ["random_reachable_q", "smooth_raw_chunks", "steering_raw_chunks", "synthetic_policy_spec"]
