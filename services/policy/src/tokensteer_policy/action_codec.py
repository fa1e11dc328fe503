"""FAST ids -> an H x D action chunk, strictly: exactly H*D coefficients, finite, or invalid.

Every FAST token is read off the policy's own FAST processor as a byte string: the UTF-8 of its
vocabulary string for a character-level BPE (decoder absent or `Fuse`: tokensteer's format), the
raw bytes for a byte-level BPE (decoder `ByteLevel`: the public FAST tokenizer). A chunk is the
strict UTF-8 decode of the concatenated bytes, one character per coefficient; every decode also
checks that the processor's own `bpe_tokenizer.decode(ids)` (what LeRobot decodes) gives the same
text, so a tokenizer that cleans or merges text across token boundaries yields an invalid chunk
instead of a silently different one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from tokensteer_proto import fast
from tokensteer_proto.errors import SpecMismatchError, TokenizationError
from tokensteer_proto.fast_processor import dequantise
from tokensteer_proto.normalize import Normalizer

from .grammar import FastGrammar


def token_bytes(bpe: Any, size: int) -> list[bytes]:
    """The byte string each of `size` token ids stands for (b"" for special tokens), by the rule of
    the proto FastTokenizer implementation for this BPE's format."""
    backend = getattr(bpe, "backend_tokenizer", None) or getattr(bpe, "_tokenizer", None)
    if backend is None:
        raise SpecMismatchError("FAST processor's bpe_tokenizer has no `tokenizers` backend")
    try:
        implementation = fast.implementation(backend.to_str())
    except TokenizationError as exc:
        raise SpecMismatchError(str(exc)) from exc
    raw = bpe.convert_ids_to_tokens(list(range(size)))
    special = set(getattr(bpe, "all_special_ids", []) or [])
    return [b or b"" for b in implementation.vocab_bytes(raw, special)]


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
        self.token_bytes = token_bytes(self.bpe, size)

    @property
    def vocab_size(self) -> int:
        return len(self.token_bytes)

    @property
    def n_coeff(self) -> int:
        return self.horizon * self.action_dim

    def grammar(self) -> FastGrammar:
        """The decoding constraint for this tokenizer and chunk shape."""
        return FastGrammar(self.token_bytes, self.n_coeff)

    def decode(self, fast_ids: list[int]) -> Decoded:
        """Decode FAST ids (end marker already removed) strictly; un-normalise only a valid chunk."""
        if not fast_ids:
            return Decoded(False, "no action tokens")
        if any(not 0 <= t < self.vocab_size for t in fast_ids):
            return Decoded(False, "token outside the FAST vocabulary")
        data = b"".join(self.token_bytes[t] for t in fast_ids)
        try:
            flat = fast.coefficients_from_bytes(data, self.min_token)
        except UnicodeDecodeError:
            return Decoded(False, "FAST bytes are not valid UTF-8 (a coefficient split across the end)")
        if self.bpe.decode(list(fast_ids)) != data.decode("utf-8"):
            return Decoded(False, "the FAST processor's decode differs from the token bytes")
        if flat.size != self.n_coeff:
            return Decoded(False, f"decodes to {flat.size} coefficients, expected {self.horizon}x{self.action_dim}={self.n_coeff}")
        norm = dequantise(flat.reshape(self.horizon, self.action_dim), self.scale)
        if not np.all(np.isfinite(norm)):
            return Decoded(False, "non-finite normalised actions")
        actions = self.normalizer.unnormalize(norm)
        if not np.all(np.isfinite(actions)):
            return Decoded(False, "non-finite actions")
        return Decoded(True, None, norm, actions)
