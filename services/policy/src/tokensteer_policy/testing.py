"""Helpers for tests and benchmarks: synthetic observations and steering tokens."""

from __future__ import annotations

import hashlib

import numpy as np
import torch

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


class HashModel:
    """A fake `ActionTokenModel` for unit tests: its logits are a fixed pseudo-random function of the
    token history (so feeding tokens in one pass or one by one agrees), plus an optional constant
    `fast_bias` on the FAST tokens (by FAST id) and `end_bias` on the end marker."""

    def __init__(self, vocab, fast_bias=None, end_bias: float = 0.0, scale: float = 3.0) -> None:
        self.vocab = vocab
        self.fast_bias = None if fast_bias is None else torch.as_tensor(fast_bias, dtype=torch.float32)
        self.end_bias, self.scale = end_bias, scale
        self.calls: list[int] = []

    def _logits(self, history: tuple) -> "torch.Tensor":
        seed = int.from_bytes(hashlib.sha256(repr(history).encode()).digest()[:8], "little")
        z = torch.randn(self.vocab.size, generator=torch.Generator().manual_seed(seed)) * self.scale
        z[self.vocab.end_id] += self.end_bias
        if self.fast_bias is not None:
            z[torch.as_tensor(self.vocab.fast_text_ids)] += self.fast_bias
        return z

    def prefill(self, observation):
        state = {"h": (observation,)}
        return state, self._logits(state["h"])

    def extend(self, state, token_ids):
        self.calls.append(len(token_ids))
        out = []
        for t in token_ids:
            state["h"] = state["h"] + (int(t),)
            out.append(self._logits(state["h"]))
        return torch.stack(out)
