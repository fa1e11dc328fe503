"""FAST ids -> an H x D action chunk, strictly: exactly H*D coefficients, finite, or invalid.

The coefficient count of every FAST token is read off the policy's own FAST processor
(`bpe_tokenizer.decode([t])`, what LeRobot decodes). The grammar constraint relies on counts
adding up over a sequence, so every decode also checks that the processor's real decode of the
whole sequence equals the concatenation of its tokens; if a tokenizer ever merged or cleaned
text across token boundaries, the chunk is invalid instead of silently different.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from tokensteer_proto.errors import SpecMismatchError
from tokensteer_proto.fast_processor import dequantise, from_text
from tokensteer_proto.normalize import Normalizer


@dataclass
class Decoded:
    """A decoded chunk: actions in the policy's units when valid, else the reason."""

    valid: bool
    reason: str | None = None
    normalized: np.ndarray | None = None
    actions: np.ndarray | None = None


class ActionCodec:
    """Strict FAST decoding plus un-normalisation for one policy."""

    def __init__(self, processor: Any, horizon: int, action_dim: int, normalizer: Normalizer) -> None:
        self.bpe = processor.bpe_tokenizer
        self.min_token = int(processor.min_token)
        self.scale = float(processor.scale)
        self.horizon = int(horizon)
        self.action_dim = int(action_dim)
        self.normalizer = normalizer
        size = int(getattr(processor, "vocab_size", 0) or len(self.bpe))
        self.strings = [self.bpe.decode([i]) for i in range(size)]
        raw = self.bpe.convert_ids_to_tokens(list(range(size)))
        bad = [i for i in range(size) if raw[i] is not None and self.strings[i] != raw[i]]
        if bad:
            raise SpecMismatchError(
                f"FAST processor decodes {len(bad)} token(s) differently from their vocabulary strings (e.g. id {bad[0]}); "
                "coefficient counts would not add up"
            )
        self.counts = np.array([len(s) for s in self.strings], dtype=np.int64)

    @property
    def vocab_size(self) -> int:
        return int(self.counts.size)

    @property
    def n_coeff(self) -> int:
        return self.horizon * self.action_dim

    def decode(self, fast_ids: list[int]) -> Decoded:
        """Decode FAST ids (end marker already removed) strictly; un-normalise only a valid chunk."""
        if not fast_ids:
            return Decoded(False, "no action tokens")
        if any(not 0 <= t < self.vocab_size for t in fast_ids):
            return Decoded(False, "token outside the FAST vocabulary")
        table = "".join(self.strings[t] for t in fast_ids)
        real = self.bpe.decode(list(fast_ids))
        if real != table:
            return Decoded(False, "FAST decode is not the concatenation of its tokens")
        if len(real) != self.n_coeff:
            return Decoded(False, f"decodes to {len(real)} coefficients, expected {self.horizon}x{self.action_dim}={self.n_coeff}")
        coeff = from_text(real, self.min_token).reshape(self.horizon, self.action_dim)
        norm = dequantise(coeff, self.scale)
        if not np.all(np.isfinite(norm)):
            return Decoded(False, "non-finite normalised actions")
        actions = self.normalizer.unnormalize(norm)
        if not np.all(np.isfinite(actions)):
            return Decoded(False, "non-finite actions")
        return Decoded(True, None, norm, actions)
