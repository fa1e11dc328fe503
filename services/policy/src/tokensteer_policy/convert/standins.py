"""Stand-in tokenizer directories in the real formats, for serving a converted model here.

The real PaliGemma tokenizer and `physical-intelligence/fast` cannot be downloaded on this
project's machines, and the openpi fixture was tokenised with stand-ins of both (its README):
text id = 1000 + UTF-8 byte, BOS 2, EOS 1, vocabulary 257,152. These builders write directories a
policy loads exactly as it loads the real ones:

- `build_byte_text_tokenizer`: a `PreTrainedTokenizerFast` in PaliGemma's id layout (pad 0, eos 1,
  bos 2, unk 3, 257,152 ids, FAST token t at `257152 - 1 - 128 - t`) whose text ids are the
  fixture's byte ids, so a prompt built by the service gives the ids openpi's code recorded;
- `build_fast_standin`: `tokensteer_proto.fast_standin`'s public-layout byte-level FAST processor
  (scale 10, as the public one), trained on smooth random DROID-shaped chunks.

Never use them with real weights: the real model's ids mean other strings.
"""

from __future__ import annotations

from pathlib import Path

PALIGEMMA_VOCAB = 257_152
BYTE_OFFSET = 1000
"""Text id of UTF-8 byte b in the stand-in: BYTE_OFFSET + b (the openpi fixture's convention)."""


def build_byte_text_tokenizer(directory: str | Path, vocab_size: int = PALIGEMMA_VOCAB) -> Path:
    """Write the byte-level PaliGemma-layout stand-in text tokenizer to `directory`."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from tokenizers.pre_tokenizers import ByteLevel
    from transformers import PreTrainedTokenizerFast

    from ..tiny import SKIP_TOKENS

    alphabet = ByteLevel.alphabet()  # the 256 characters byte-level BPE writes bytes as
    byte_char = {b: c for b, c in enumerate(sorted(alphabet, key=_byte_of))}
    vocab = {"<pad>": 0, "<eos>": 1, "<bos>": 2, "<unk>": 3}
    for b, ch in byte_char.items():
        vocab[ch] = BYTE_OFFSET + b
    taken = set(vocab.values())
    for i in range(vocab_size):
        if i not in taken:
            t = vocab_size - 1 - SKIP_TOKENS - i
            vocab[f"<fast{t}>" if 0 <= t else f"<unused{i}>"] = i
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tok.decoder = decoders.ByteLevel()
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
                                   unk_token="<unk>", add_bos_token=True, add_eos_token=False)
    root = Path(directory)
    fast.save_pretrained(root)
    return root


def _byte_of(ch: str) -> int:
    """The byte GPT-2's byte-to-unicode table writes as `ch` (printable bytes are themselves)."""
    o = ord(ch)
    if 33 <= o <= 126 or 161 <= o <= 172 or 174 <= o <= 255:
        return o
    # the 68 non-printable bytes, in order, are written as chr(256), chr(257), ...
    rest = [b for b in range(256) if not (33 <= b <= 126 or 161 <= b <= 172 or 174 <= b <= 255)]
    return rest[o - 256]


def build_fast_standin(directory: str | Path, horizon: int = 10, action_dim: int = 8, *, vocab_size: int = 1024,
                       seed: int = 0) -> Path:
    """Write a public-layout (byte-level BPE) FAST processor stand-in for (horizon, action_dim) chunks."""
    import numpy as np

    from tokensteer_proto.fast_standin import build_public_standin

    from ..tiny import random_chunks

    chunks = np.concatenate([random_chunks(2000, horizon, action_dim, seed), np.ones((2, horizon, action_dim)),
                             -np.ones((2, horizon, action_dim))])
    return build_public_standin(directory, chunks, scale=10.0, vocab_size=vocab_size)
