"""Helpers for tests and benchmarks: synthetic observations and steering tokens."""

from __future__ import annotations

import numpy as np

from tokensteer_proto.messages import Observation


def make_obs(seed: int = 0, instruction: str = "Pick up the block and place it in the bowl",
             episode_id: str = "ep", side: int = 40) -> Observation:
    """A random observation (noise images, random joints)."""
    rng = np.random.default_rng(seed)
    return Observation.now(
        "test", seed, episode_id=episode_id, step=seed,
        exterior_image=rng.integers(0, 255, (side, side + 8, 3), dtype=np.uint8),
        wrist_image=rng.integers(0, 255, (side, side + 8, 3), dtype=np.uint8),
        joint_position=rng.normal(size=7), gripper_position=float(rng.uniform()), instruction=instruction,
    )


def constant_chunk(seed: int, horizon: int = 10, dim: int = 8, amp: float = 0.6) -> np.ndarray:
    """A normalised chunk holding one random velocity over the whole horizon (like a steering chunk)."""
    return np.tile(np.random.default_rng(seed).uniform(-amp, amp, dim), (horizon, 1))
