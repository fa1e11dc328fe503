"""A stand-in for the public FAST tokenizer directory (`physical-intelligence/fast`), for tests.

The real files cannot be fetched here, so tests build one the way the public processor's `fit`
builds its tokenizer: a `tokenizers.ByteLevelBPETokenizer` whose inner tokenizer is trained
(`train_from_iterator`, `min_frequency=2`, no special tokens) on the chr(coefficient - min_token)
strings of the data, with chr(0) .. chr(max - min) seeded as the initial alphabet, min/max taken
from the data; wrapped in a `PreTrainedTokenizerFast` and saved in the public layout:
processor_config.json (scale, vocab_size, min_token, time_horizon/action_dim null, auto_map),
tokenizer.json + tokenizer_config.json, and `processing_action_tokenizer.py`. That processor is
written here (not the public code): `__call__` and `decode` follow the public processor's
documented behaviour (coefficients below min_token raised to it, nothing clipped above; a failed
decode gives zeros), its `bpe_tokenizer` comes from `AutoTokenizer`, as `ProcessorMixin` loads it.
Needs `transformers` (imported lazily).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.fft import dct

PROCESSOR_FILE = "processing_action_tokenizer.py"
PROCESSOR_CLASS = "UniversalActionProcessor"

PROCESSOR_SOURCE = '''"""Test stand-in with the public FAST processor's interface (written by tokensteer_proto.fast_standin)."""
import json
import os

import numpy as np
from scipy.fft import dct, idct


class UniversalActionProcessor:
    def __init__(self, bpe_tokenizer, scale=10, vocab_size=1024, min_token=0, *, action_dim=None, time_horizon=None):
        self.bpe_tokenizer = bpe_tokenizer
        self.scale, self.vocab_size, self.min_token = scale, vocab_size, min_token
        self.time_horizon, self.action_dim = time_horizon, action_dim

    def __call__(self, action_chunk):
        chunks = np.asarray(action_chunk)
        if chunks.ndim == 2:
            chunks = chunks[None]
        coeff = np.around(dct(chunks, axis=1, norm="ortho") * self.scale)
        out = []
        for c in coeff:
            shifted = np.maximum(c.reshape(-1) - self.min_token, 0).astype(int)
            out.append(self.bpe_tokenizer("".join(chr(v) for v in shifted))["input_ids"])
        return out

    def decode(self, tokens, *, time_horizon=None, action_dim=None):
        horizon, dim = time_horizon or self.time_horizon, action_dim or self.action_dim
        out = []
        for ids in tokens:
            coeff = np.array([ord(ch) for ch in self.bpe_tokenizer.decode(ids)]) + self.min_token
            if coeff.shape[0] != horizon * dim:
                coeff = np.zeros(horizon * dim)
            out.append(idct(coeff.reshape(horizon, dim) / self.scale, axis=0, norm="ortho"))
        return np.stack(out)

    @classmethod
    def register_for_auto_class(cls, auto_class="AutoProcessor"):
        cls._auto_class = auto_class

    @classmethod
    def from_pretrained(cls, path, **kwargs):
        from transformers import AutoTokenizer

        with open(os.path.join(path, "processor_config.json"), encoding="utf-8") as f:
            cfg = json.load(f)
        keys = ("scale", "vocab_size", "min_token", "action_dim", "time_horizon")
        return cls(AutoTokenizer.from_pretrained(path), **{k: cfg[k] for k in keys if k in cfg})
'''


def coefficient_strings(chunks: np.ndarray, scale: float) -> tuple[list[str], int, int]:
    """The public fit's training strings: frequency-major quantised DCT coefficients minus their
    minimum, one chr() each; and that (min, max)."""
    coeffs = [np.around(dct(np.asarray(c, dtype=np.float64), axis=0, norm="ortho").reshape(-1) * scale) for c in chunks]
    lo, hi = int(np.concatenate(coeffs).min()), int(np.concatenate(coeffs).max())
    return ["".join(chr(int(v) - lo) for v in c) for c in coeffs], lo, hi


def build_public_standin(directory: str | Path, chunks: np.ndarray, *, scale: float = 10.0,
                         vocab_size: int = 1024) -> Path:
    """Train and save a public-layout byte-level FAST tokenizer over `chunks` (N, H, D)."""
    from tokenizers import ByteLevelBPETokenizer
    from tokenizers.trainers import BpeTrainer
    from transformers import PreTrainedTokenizerFast

    texts, lo, hi = coefficient_strings(chunks, scale)
    if hi - lo > vocab_size:
        raise ValueError(f"vocab_size {vocab_size} is smaller than the coefficient range {hi - lo}")
    bpe = ByteLevelBPETokenizer()
    trainer = BpeTrainer(vocab_size=vocab_size, min_frequency=2, show_progress=False, special_tokens=[],
                         initial_alphabet=[chr(i) for i in range(hi - lo + 1)], max_token_length=10000)
    bpe._tokenizer.train_from_iterator(texts, trainer=trainer)  # noqa: SLF001 - as the public fit does
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    PreTrainedTokenizerFast(tokenizer_object=bpe, clean_up_tokenization_spaces=False).save_pretrained(root)
    config = {
        "action_dim": None,
        "auto_map": {"AutoProcessor": f"{PROCESSOR_FILE[:-3]}.{PROCESSOR_CLASS}"},
        "min_token": lo,
        "processor_class": PROCESSOR_CLASS,
        "scale": scale,
        "time_horizon": None,
        "vocab_size": vocab_size,
    }
    (root / "processor_config.json").write_text(json.dumps(config, indent=2))
    (root / PROCESSOR_FILE).write_text(PROCESSOR_SOURCE)
    return root
