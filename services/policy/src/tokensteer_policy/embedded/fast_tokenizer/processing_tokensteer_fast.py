"""FAST action processor in the layout `transformers.AutoProcessor` loads with `trust_remote_code`.

This file is copied verbatim into every saved tokenizer directory (as `processing_tokensteer_fast.py`),
so it must stay self-contained: numpy, scipy and `tokenizers` only (transformers is imported lazily,
and only to give LeRobot a `bpe_tokenizer` whose `decode` accepts tensors).

The token math, shared with `tokensteer_proto.fast`:
  chunk (H x D) --orthonormal DCT-II over time, per dim--> coefficients (H x D)
  --x scale, round--> integers --flatten frequency-major (row k holds every dim's k-th
  coefficient)--> H*D ints --minus min_token, chr()--> a string --BPE--> token ids.
Decoding reverses it: ids -> token strings -> concatenated chars -> ord() + min_token -> (H, D)
-> / scale -> inverse DCT. The BPE may be character-level (tokensteer's) or byte-level (the public
FAST tokenizer's, written here by `tokensteer_proto.fast.write_blob`): `bpe_tokenizer` decodes both.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
from scipy.fft import dct, idct

PROCESSOR_CONFIG = "processor_config.json"
TOKENIZER_FILE = "tokenizer.json"
PROCESSOR_FILE = "processing_tokensteer_fast.py"
PROCESSOR_CLASS = "TokensteerFastProcessor"
FORMAT = "tokensteer-fast-1"


def quantise(chunk: np.ndarray, scale: float) -> np.ndarray:
    """(H, D) float chunk -> (H, D) int64 quantised DCT coefficients (row k = frequency k)."""
    coeff = dct(np.asarray(chunk, dtype=np.float64), type=2, axis=0, norm="ortho")
    return np.rint(coeff * scale).astype(np.int64)


def dequantise(coeff: np.ndarray, scale: float) -> np.ndarray:
    """(H, D) integer coefficients -> (H, D) float chunk."""
    return idct(np.asarray(coeff, dtype=np.float64) / scale, type=2, axis=0, norm="ortho")


def to_text(coeff: np.ndarray, min_token: int) -> str:
    """Frequency-major flatten, shift by min_token, map each integer to one character."""
    return "".join(map(chr, (coeff.reshape(-1) - min_token).tolist()))


def from_text(text: str, min_token: int) -> np.ndarray:
    """Inverse of `to_text` (flat int64 array)."""
    return np.fromiter(map(ord, text), dtype=np.int64, count=len(text)) + min_token


class TokensteerFastProcessor:
    """FAST action processor: `__call__(chunks) -> ids`, `decode(ids, H, D) -> chunks`.

    Attributes LeRobot's pi0-FAST reads: `bpe_tokenizer` (its `decode(ids)` returns the
    concatenated token strings), `min_token`, `scale`; plus `max_token`, `time_horizon`,
    `action_dim`, `vocab_size`.
    """

    def __init__(self, bpe_tokenizer: Any, scale: float, min_token: int, max_token: int,
                 time_horizon: int | None, action_dim: int | None, vocab_size: int) -> None:
        self.bpe_tokenizer = bpe_tokenizer
        self.scale = float(scale)
        self.min_token = int(min_token)
        self.max_token = int(max_token)
        # None when the config leaves the shape open (a public FAST config): pass it to `decode`
        self.time_horizon = None if time_horizon is None else int(time_horizon)
        self.action_dim = None if action_dim is None else int(action_dim)
        self.vocab_size = int(vocab_size)

    def __call__(self, action_chunk: Any) -> list[list[int]]:
        """Tokenise a chunk (H, D) or a batch (B, H, D); coefficients are clipped to the alphabet
        (as the public FAST processor clips), so training never fails on an outlier."""
        chunks = np.asarray(action_chunk, dtype=np.float64)
        if chunks.ndim == 2:
            chunks = chunks[None]
        if chunks.ndim != 3:
            raise ValueError(f"expected (H, D) or (B, H, D) actions, got shape {chunks.shape}")
        out = []
        for chunk in chunks:
            coeff = np.clip(quantise(chunk, self.scale), self.min_token, self.max_token)
            out.append(list(self.bpe_tokenizer(to_text(coeff, self.min_token))["input_ids"]))
        return out

    def decode(self, tokens: Any, time_horizon: int | None = None, action_dim: int | None = None,
               relaxed: bool = False) -> np.ndarray:
        """Decode a list of id lists to (B, H, D). Strict: raises ValueError unless every list
        decodes to exactly H*D coefficients. `relaxed=True` pads/truncates (analysis only)."""
        if not (time_horizon or self.time_horizon) or not (action_dim or self.action_dim):
            raise ValueError("the chunk shape is not in the config: pass time_horizon and action_dim")
        horizon = int(time_horizon or self.time_horizon)
        dim = int(action_dim or self.action_dim)
        out = []
        for ids in tokens:
            ids = [int(i) for i in ids]
            if any(i < 0 or i >= self.vocab_size for i in ids):
                raise ValueError(f"token id outside [0, {self.vocab_size})")
            flat = from_text(self.bpe_tokenizer.decode(ids), self.min_token)
            n = horizon * dim
            if flat.shape[0] != n:
                if not relaxed:
                    raise ValueError(f"ids decode to {flat.shape[0]} coefficients, expected {n}")
                flat = np.pad(flat[:n], (0, max(0, n - flat.shape[0])))
            out.append(dequantise(flat.reshape(horizon, dim), self.scale))
        return np.stack(out) if out else np.zeros((0, horizon, dim))

    @classmethod
    def register_for_auto_class(cls, auto_class: str = "AutoProcessor") -> None:
        """Called by `AutoProcessor` after loading remote code; we only record it."""
        cls._auto_class = auto_class

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path: str | os.PathLike, **kwargs: Any) -> TokensteerFastProcessor:
        """Load from a local directory (what `AutoProcessor.from_pretrained` calls)."""
        root = os.fspath(pretrained_model_name_or_path)
        with open(os.path.join(root, PROCESSOR_CONFIG), encoding="utf-8") as f:
            cfg = json.load(f)
        from transformers import PreTrainedTokenizerFast

        bpe = PreTrainedTokenizerFast(
            tokenizer_file=os.path.join(root, TOKENIZER_FILE), clean_up_tokenization_spaces=False
        )
        return cls(bpe, cfg["scale"], cfg["min_token"], cfg["max_token"], cfg.get("time_horizon"),
                   cfg.get("action_dim"), cfg["vocab_size"])
