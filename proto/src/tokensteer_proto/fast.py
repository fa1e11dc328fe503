"""The FAST action tokenizer: the action-token contract shared by kinematics and policy.

`FastTokenizer.fit(chunks, scale, vocab_size)` learns a BPE vocabulary over quantised DCT
coefficients (see `fast_processor` for the math). `encode` and `decode` are strict: a chunk
whose coefficients fall outside the alphabet, or ids that do not decode to exactly H x D
coefficients, raise `TokenizationError` — nothing is clipped, padded or zero-filled unless
`relaxed=True` is asked for (analysis only).

`save(dir)` writes a directory that both `FastTokenizer.load(dir)` and
`transformers.AutoProcessor.from_pretrained(dir, trust_remote_code=True)` (hence LeRobot's
pi0-FAST) read; `to_blob`/`load_blob` carry it as `PolicySpec.tokenizer_files`.

Two layouts load, one `FastTokenizer` implementation each:
- `CharLevelFastTokenizer`, tokensteer's (`"format": "tokensteer-fast-1"` in processor_config.json): a character-level BPE,
  one character per coefficient, fitted by `fit`.
- `ByteLevelFastTokenizer`, the public FAST processor's (`physical-intelligence/fast`: no `format` key; scale, vocab_size,
  min_token and, often null, time_horizon / action_dim in processor_config.json or
  preprocessor_config.json; a `PreTrainedTokenizerFast` tokenizer.json whose BPE is byte-level).
  A byte-level token is a byte string that may hold part of a multi-byte UTF-8 character, so a
  chunk is the strict UTF-8 decode of its tokens' concatenated bytes. `encode` gives the ids the
  public processor's `__call__` gives (its BPE on the same chr()-mapped text), checked to decode
  back exactly (a BPE seeded with fewer than 324 characters may lack the byte tokens of
  characters absent from its data, and would drop those bytes; the public one, seeded with 709,
  has all 256); `max_token`, absent from the public config, is the top of the contiguous run
  chr(0), chr(1), ... the public `fit` seeds the vocabulary with (the coefficient range it was
  trained on). Its processor code (`processing_action_tokenizer.py`) is never read, carried or
  written.
"""

from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from importlib import resources
from pathlib import Path
from typing import ClassVar, Sequence

import numpy as np
from tokenizers import Tokenizer, decoders, models, trainers

from . import fast_processor as fp
from .errors import SpecMismatchError, TokenizationError

PREPROCESSOR_CONFIG = "preprocessor_config.json"
"""The other name a public-layout processor config may have (exactly one config per directory)."""
TOKENIZER_CONFIG = "tokenizer_config.json"
SPECIAL_TOKENS_MAP = "special_tokens_map.json"
TOKENSTEER_FILES = (fp.PROCESSOR_CONFIG, fp.TOKENIZER_FILE, fp.PROCESSOR_FILE)
"""The files of a tokensteer-format tokenizer directory."""
BLOB_FILES = TOKENSTEER_FILES + (PREPROCESSOR_CONFIG, TOKENIZER_CONFIG, SPECIAL_TOKENS_MAP)
"""The only names `load_blob`/`write_blob` accept (no code but this package's own processor)."""
MAX_BLOB_BYTES = 2 * 1024 * 1024


def byte_decoder() -> dict[str, int]:
    """The byte-level BPE's printable character -> byte table (GPT-2's; inverse of the encoder)."""
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("\u00a1"), ord("\u00ac") + 1),
                 *range(ord("\u00ae"), ord("\u00ff") + 1)]
    chars = printable[:]
    extra = 0
    for b in range(256):
        if b not in printable:
            printable.append(b)
            chars.append(256 + extra)
            extra += 1
    return {chr(c): b for b, c in zip(printable, chars)}


def decoder_kind(tokenizer_json: str) -> str | None:
    """A BPE's decoder kind, from its `tokenizer.json` text: ByteLevel, Fuse, None (no decoder) or
    the unsupported type(s). ByteLevel means the public FAST format, None/Fuse tokensteer's."""
    decoder = json.loads(tokenizer_json).get("decoder") or {}
    kind = decoder.get("type")
    if kind == "Sequence":
        kinds = {d.get("type") for d in decoder.get("decoders", [])}
        kind = "ByteLevel" if "ByteLevel" in kinds else ("Fuse" if kinds <= {"Fuse"} else ",".join(sorted(map(str, kinds))))
    return kind


def coefficients_from_bytes(data: bytes, min_token: int) -> np.ndarray:
    """FAST bytes -> flat int64 coefficients: their strict UTF-8 text, one character per coefficient,
    shifted by `min_token` (UnicodeDecodeError if not valid UTF-8). The one decode arithmetic the
    tokenizer, the policy's chunk codec and its steering rules' per-token coefficients share."""
    return fp.from_text(data.decode("utf-8", errors="strict"), min_token)


class FastTokenizer(ABC):
    """A fitted FAST tokenizer for H x D chunks (values normally normalised into [-1, 1]).

    Two formats (module docstring), one implementation each: `CharLevelFastTokenizer` (tokensteer's,
    what `fit` makes) and `ByteLevelFastTokenizer` (the public FAST processor's). They differ only in
    how a vocabulary text becomes bytes (`text_bytes`), how ids become coefficients, and what a
    directory of them holds; `load`/`load_blob` pick the implementation."""

    byte_level: ClassVar[bool]
    """The BPE is byte-level (the public layout): a token may hold part of a coefficient."""

    def __init__(self, bpe: Tokenizer, *, scale: float, min_token: int, max_token: int,
                 time_horizon: int | None, action_dim: int | None) -> None:
        if not (scale > 0 and math.isfinite(scale)) or min_token > 0 or max_token < 0:
            raise TokenizationError(f"bad tokenizer parameters: scale={scale}, tokens [{min_token}, {max_token}]")
        if (time_horizon is None) != (action_dim is None) or (time_horizon is not None and (time_horizon < 1 or action_dim < 1)):
            raise TokenizationError(f"bad chunk shape ({time_horizon}, {action_dim})")
        self.bpe = bpe
        self.scale = float(scale)
        self.min_token = int(min_token)
        self.max_token = int(max_token)
        self.time_horizon = None if time_horizon is None else int(time_horizon)
        """None for a public tokenizer whose config leaves the shape open (pass it to `load_blob`)."""
        self.action_dim = None if action_dim is None else int(action_dim)
        self._bytes: list[bytes | None] = []
        """The byte string each id stands for; None for ids that are not action tokens."""

    # ------------------------------------------------------ the two formats
    @staticmethod
    @abstractmethod
    def text_bytes(text: str) -> bytes | None:
        """The byte string one token's vocabulary text stands for (None: it stands for none)."""

    @classmethod
    def vocab_bytes(cls, texts: Sequence[str | None], special: set[int]) -> list[bytes | None]:
        """`text_bytes` of every id's vocabulary text; None for a missing or special token. The one
        rule both this tokenizer and the policy's codec read token bytes by."""
        return [None if not text or i in special else cls.text_bytes(text) for i, text in enumerate(texts)]

    @abstractmethod
    def _flat_coefficients(self, ids: list[int], relaxed: bool) -> np.ndarray:
        """Known ids -> flat int64 coefficients (any count; the caller checks it)."""

    @abstractmethod
    def config(self) -> dict:
        """The processor_config.json contents."""

    @abstractmethod
    def to_blob(self) -> dict[str, bytes]:
        """The tokenizer directory as file name -> bytes (for `PolicySpec.tokenizer_files`)."""

    @abstractmethod
    def _directory_files(self, files: dict[str, bytes]) -> dict[str, bytes]:
        """The data files `write_blob` writes for this tokenizer's validated blob `files` (no code)."""

    # ----------------------------------------------------------------- fitting
    @classmethod
    def fit(cls, chunks: np.ndarray, scale: float = 10.0, vocab_size: int = 1024, *,
            bound: float = 1.0, min_frequency: int = 2) -> CharLevelFastTokenizer:
        """Fit a character-level BPE (tokensteer's format) on `chunks` (N, H, D). The alphabet covers
        every coefficient seen in the data and every coefficient any chunk with |values| <= `bound`
        can produce (|c| <= bound*sqrt(H)*scale), so every normalised chunk is encodable.
        `vocab_size` must exceed the alphabet size."""
        data = np.asarray(chunks, dtype=np.float64)
        if data.ndim != 3 or data.shape[0] < 1 or not np.all(np.isfinite(data)):
            raise TokenizationError(f"fit needs finite chunks of shape (N, H, D), got {data.shape}")
        _, horizon, dim = data.shape
        coeffs = [fp.quantise(c, scale) for c in data]
        reach = int(math.ceil(bound * math.sqrt(horizon) * scale))
        lo = min(-reach, min(int(c.min()) for c in coeffs))
        hi = max(reach, max(int(c.max()) for c in coeffs))
        alphabet = [chr(i) for i in range(hi - lo + 1)]
        if vocab_size <= len(alphabet):
            raise TokenizationError(f"vocab_size {vocab_size} must exceed the alphabet size {len(alphabet)}")
        bpe = Tokenizer(models.BPE())
        bpe.decoder = decoders.Fuse()
        trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=min_frequency, show_progress=False,
                                      special_tokens=[], initial_alphabet=alphabet, limit_alphabet=len(alphabet))
        bpe.train_from_iterator((fp.to_text(c, lo) for c in coeffs), trainer=trainer, length=len(coeffs))
        return CharLevelFastTokenizer(bpe, scale=scale, min_token=lo, max_token=hi, time_horizon=horizon, action_dim=dim)

    # ------------------------------------------------------------- properties
    @property
    def vocab_size(self) -> int:
        """Number of FAST token ids (0 .. vocab_size-1)."""
        return len(self._bytes)

    def token_bytes(self) -> list[bytes]:
        """The byte string each id stands for: its text's UTF-8 (character-level) or its raw bytes
        (byte-level); b"" for ids that are not action tokens. What the policy's codec reads."""
        return [b or b"" for b in self._bytes]

    # ------------------------------------------------------- encode / decode
    def _check_shape(self, chunk: np.ndarray) -> None:
        if self.time_horizon is None and chunk.ndim == 2 and min(chunk.shape) >= 1:
            return  # a public tokenizer loaded without a shape takes any (H, D) chunk, as its processor does
        if chunk.shape != (self.time_horizon, self.action_dim):
            raise SpecMismatchError(f"chunk of shape {chunk.shape}, tokenizer is for "
                                    f"({self.time_horizon}, {self.action_dim})")

    def coefficients(self, chunk: np.ndarray) -> np.ndarray:
        """(H, D) chunk -> (H, D) quantised DCT coefficients, strict about shape and range."""
        arr = np.asarray(chunk, dtype=np.float64)
        self._check_shape(arr)
        if not np.all(np.isfinite(arr)):
            raise TokenizationError("chunk holds NaN or infinity")
        coeff = fp.quantise(arr, self.scale)
        if coeff.min() < self.min_token or coeff.max() > self.max_token:
            raise TokenizationError(f"chunk coefficients span [{coeff.min()}, {coeff.max()}], outside the "
                                    f"tokenizer's [{self.min_token}, {self.max_token}]; is it normalised?")
        return coeff

    def encode(self, chunk: np.ndarray) -> np.ndarray:
        """(H, D) chunk -> int64 FAST token ids. Raises TokenizationError / SpecMismatchError."""
        return np.asarray(self.bpe.encode(fp.to_text(self.coefficients(chunk), self.min_token)).ids, dtype=np.int64)

    def decode_coefficients(self, ids: np.ndarray | list[int], horizon: int | None = None,
                            dim: int | None = None, *, relaxed: bool = False) -> np.ndarray:
        """Ids -> (H, D) integer coefficients. Strict unless `relaxed` (then unknown ids are
        dropped and the coefficients truncated/zero-padded to H*D, as LeRobot's relaxed mode)."""
        horizon = self.time_horizon if horizon is None else int(horizon)
        dim = self.action_dim if dim is None else int(dim)
        if horizon is None or dim is None:
            raise TokenizationError("this tokenizer's config leaves the chunk shape open: pass horizon and dim")
        arr = np.asarray(ids)
        if arr.ndim != 1 or (arr.size and arr.dtype.kind not in "iu"):
            raise TokenizationError(f"ids must be a flat integer sequence, got dtype {arr.dtype} shape {arr.shape}")
        bad = (arr < 0) | (arr >= self.vocab_size)
        if not bad.all():  # ids inside the vocabulary that stand for no bytes are unknown too
            bad[~bad] = [self._bytes[i] is None for i in arr[~bad].tolist()]
        if bad.any():
            if not relaxed:
                raise TokenizationError(f"unknown token id(s) {arr[bad][:5].tolist()} (vocab {self.vocab_size})")
            arr = arr[~bad]
        n = horizon * dim
        flat = self._flat_coefficients(arr.tolist(), relaxed)
        if flat.shape[0] != n:
            if not relaxed:
                raise TokenizationError(f"{arr.size} ids decode to {flat.shape[0]} coefficients, expected {horizon}x{dim}={n}")
            flat = np.pad(flat[:n], (0, max(0, n - flat.shape[0])))
        return flat.reshape(horizon, dim)

    def decode(self, ids: np.ndarray | list[int], horizon: int | None = None, dim: int | None = None,
               *, relaxed: bool = False) -> np.ndarray:
        """Ids -> (H, D) float chunk. Raises TokenizationError unless they decode to exactly H x D."""
        return fp.dequantise(self.decode_coefficients(ids, horizon, dim, relaxed=relaxed), self.scale)

    # -------------------------------------------------------- save / load
    def save(self, directory: str | Path) -> Path:
        """Write the directory (created if missing) that `load` and `AutoProcessor` read."""
        return write_blob(self.to_blob(), directory)

    @classmethod
    def load(cls, directory: str | Path, *, time_horizon: int | None = None,
             action_dim: int | None = None) -> FastTokenizer:
        """Read a directory written by `save`, or one in the public FAST processor's layout."""
        root = Path(directory)
        if not (root / fp.TOKENIZER_FILE).is_file():
            raise TokenizationError(f"tokenizer directory {root} lacks {fp.TOKENIZER_FILE}")
        names = [n for n in BLOB_FILES if n != fp.PROCESSOR_FILE and (root / n).is_file()]
        return load_blob({n: (root / n).read_bytes() for n in names}, time_horizon=time_horizon, action_dim=action_dim)

    def fingerprint(self) -> str:
        """Short hash of the config and vocabulary (equal tokenizers, equal fingerprints)."""
        import hashlib

        h = hashlib.sha256(json.dumps(self.config(), sort_keys=True).encode() + self.bpe.to_str().encode())
        return h.hexdigest()[:16]


class CharLevelFastTokenizer(FastTokenizer):
    """tokensteer's format: a character-level BPE, every token whole characters, one per coefficient."""

    byte_level: ClassVar[bool] = False

    def __init__(self, bpe: Tokenizer, *, scale: float, min_token: int, max_token: int,
                 time_horizon: int | None, action_dim: int | None) -> None:
        super().__init__(bpe, scale=scale, min_token=min_token, max_token=max_token,
                         time_horizon=time_horizon, action_dim=action_dim)
        alphabet = self.max_token - self.min_token + 1
        texts = [bpe.id_to_token(i) for i in range(bpe.get_vocab_size())]
        codes: list[np.ndarray] = []
        for i, text in enumerate(texts):
            if not text:
                raise TokenizationError(f"BPE vocabulary has no token for id {i}")
            values = fp.from_text(text, 0)
            if values.min() < 0 or values.max() >= alphabet:
                raise TokenizationError(f"token {i} holds characters outside the {alphabet}-symbol alphabet")
            codes.append(values + self.min_token)
        self._codes = codes
        self._bytes = self.vocab_bytes(texts, special=set())

    @staticmethod
    def text_bytes(text: str) -> bytes:
        return text.encode("utf-8")

    def coefficient_counts(self) -> np.ndarray:
        """(vocab_size,) int64: how many DCT coefficients each token id expands to."""
        return np.array([c.shape[0] for c in self._codes], dtype=np.int64)

    def token_coefficients(self, token_id: int) -> np.ndarray:
        """The quantised coefficients (already shifted back by min_token) token `token_id` stands for."""
        if not 0 <= token_id < self.vocab_size:
            raise TokenizationError(f"token id {token_id} outside [0, {self.vocab_size})")
        return self._codes[token_id].copy()

    def _flat_coefficients(self, ids: list[int], relaxed: bool) -> np.ndarray:
        parts = [self._codes[i] for i in ids]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)

    def config(self) -> dict:
        return {
            "processor_class": fp.PROCESSOR_CLASS,
            "auto_map": {"AutoProcessor": f"{fp.PROCESSOR_FILE[:-3]}.{fp.PROCESSOR_CLASS}"},
            "format": fp.FORMAT,
            "scale": self.scale,
            "min_token": self.min_token,
            "max_token": self.max_token,
            "vocab_size": self.vocab_size,
            "time_horizon": self.time_horizon,
            "action_dim": self.action_dim,
        }

    def to_blob(self) -> dict[str, bytes]:
        """Config, BPE and this package's processor source."""
        source = resources.files("tokensteer_proto").joinpath("fast_processor.py").read_bytes()
        return {
            fp.PROCESSOR_CONFIG: json.dumps(self.config(), indent=2).encode(),
            fp.TOKENIZER_FILE: self.bpe.to_str().encode(),
            fp.PROCESSOR_FILE: source,
        }

    def _directory_files(self, files: dict[str, bytes]) -> dict[str, bytes]:
        return {name: files[name] for name in (fp.PROCESSOR_CONFIG, fp.TOKENIZER_FILE)}


class ByteLevelFastTokenizer(FastTokenizer):
    """The public FAST processor's format: a byte-level BPE whose tokens may hold part of a
    multi-byte character; ids the BPE lacks, special tokens and tokens no encoding produces are
    unknown ids."""

    byte_level: ClassVar[bool] = True
    _TABLE: ClassVar[dict[str, int] | None] = None

    def __init__(self, bpe: Tokenizer, *, scale: float, min_token: int, max_token: int,
                 time_horizon: int | None, action_dim: int | None, vocab_size: int | None = None,
                 config: dict | None = None, files: dict[str, bytes] | None = None) -> None:
        """`vocab_size` is the config's; `config` and the data `files` are kept as loaded (what
        `config()` and `to_blob` give back)."""
        super().__init__(bpe, scale=scale, min_token=min_token, max_token=max_token,
                         time_horizon=time_horizon, action_dim=action_dim)
        self._config = config
        self._files = files
        size = int(vocab_size) if vocab_size is not None else bpe.get_vocab_size()
        if bpe.get_vocab_size() > size:
            raise TokenizationError(f"BPE has {bpe.get_vocab_size()} ids, the config's vocab_size is {size}")
        # no token, a special token, or a seeded raw character: None, never encoded
        self._bytes = self.vocab_bytes([bpe.id_to_token(i) for i in range(size)],
                                       special=set(bpe.get_added_tokens_decoder()))
        if not any(b is not None for b in self._bytes):
            raise TokenizationError("byte-level BPE has no byte tokens")

    @staticmethod
    def text_bytes(text: str) -> bytes | None:
        """Raw bytes through GPT-2's table; None for a text with characters outside it."""
        if ByteLevelFastTokenizer._TABLE is None:
            ByteLevelFastTokenizer._TABLE = byte_decoder()
        table = ByteLevelFastTokenizer._TABLE
        return None if any(ch not in table for ch in text) else bytes(table[ch] for ch in text)

    def encode(self, chunk: np.ndarray) -> np.ndarray:
        """As `FastTokenizer.encode`, the ids checked to decode back to the chunk's coefficients (a
        BPE without some byte would otherwise drop it silently)."""
        coeff = self.coefficients(chunk)
        ids = super().encode(chunk)
        try:
            back = self.decode_coefficients(ids, *coeff.shape)
        except TokenizationError as exc:
            raise TokenizationError(f"the byte-level BPE cannot encode this chunk exactly: {exc}") from exc
        if not np.array_equal(back, coeff):
            raise TokenizationError("the byte-level BPE cannot encode this chunk exactly")
        return ids

    def _flat_coefficients(self, ids: list[int], relaxed: bool) -> np.ndarray:
        """Byte tokens -> flat coefficients: strict UTF-8, the BPE's own decode agreeing (what
        LeRobot decodes with), every coefficient inside [min_token, max_token]."""
        data = b"".join(self._bytes[i] for i in ids)
        try:
            flat = coefficients_from_bytes(data, self.min_token)
        except UnicodeDecodeError as exc:
            if not relaxed:
                raise TokenizationError(f"FAST bytes are not valid UTF-8 ({exc.reason} at byte {exc.start})") from exc
            # what the tokenizer's lossy decode gives
            return fp.from_text(data.decode("utf-8", errors="replace"), self.min_token)
        if not relaxed:
            if self.bpe.decode(ids, skip_special_tokens=False) != data.decode("utf-8"):
                raise TokenizationError("the BPE's own decode differs from the tokens' bytes")
            if flat.size and (flat.min() < self.min_token or flat.max() > self.max_token):
                raise TokenizationError(f"ids decode to coefficients in [{flat.min()}, {flat.max()}], outside the "
                                        f"tokenizer's [{self.min_token}, {self.max_token}]")
        return flat

    def config(self) -> dict:
        """As loaded."""
        return dict(self._config or {})

    def to_blob(self) -> dict[str, bytes]:
        """The data files as loaded (no processor code)."""
        return dict(self._files or {})

    def _directory_files(self, files: dict[str, bytes]) -> dict[str, bytes]:
        """Its data files as they came, except the config: written as processor_config.json with
        `auto_map` pointed at this package's processor (which reads byte-level tokenizers too) and
        `max_token` filled in, so `AutoProcessor` loads it without the sender's code."""
        cfg = self.config()
        cfg.update(processor_class=fp.PROCESSOR_CLASS, max_token=self.max_token,
                   auto_map={"AutoProcessor": f"{fp.PROCESSOR_FILE[:-3]}.{fp.PROCESSOR_CLASS}"})
        blob = {name: files[name] for name in (fp.TOKENIZER_FILE, TOKENIZER_CONFIG, SPECIAL_TOKENS_MAP) if name in files}
        blob[fp.PROCESSOR_CONFIG] = json.dumps(cfg, indent=2).encode()
        return blob


def implementation(tokenizer_json: str) -> type[FastTokenizer]:
    """The FastTokenizer implementation for a BPE, by its decoder kind (`decoder_kind`): ByteLevel
    -> ByteLevelFastTokenizer, none or Fuse -> CharLevelFastTokenizer; TokenizationError otherwise."""
    kind = decoder_kind(tokenizer_json)
    if kind == "ByteLevel":
        return ByteLevelFastTokenizer
    if kind in (None, "Fuse"):
        return CharLevelFastTokenizer
    raise TokenizationError(f"FAST tokenizer decoder {kind!r} is not supported (ByteLevel or none/Fuse)")


def _check_names(files: dict[str, bytes]) -> None:
    unknown = sorted(set(files) - set(BLOB_FILES))
    if unknown:
        raise TokenizationError(f"unexpected tokenizer file(s) {unknown}; allowed: {list(BLOB_FILES)}")
    for name, data in files.items():
        if not isinstance(data, (bytes, bytearray)) or len(data) > MAX_BLOB_BYTES:
            raise TokenizationError(f"tokenizer file {name} is not bytes or is over {MAX_BLOB_BYTES} bytes")


def to_blob(directory: str | Path) -> dict[str, bytes]:
    """Read a tokenizer directory into file name -> bytes (validated by loading it). Only the
    known names are read: a public directory's `processing_action_tokenizer.py` stays behind."""
    root = Path(directory)
    files = {name: (root / name).read_bytes() for name in BLOB_FILES if (root / name).is_file()}
    load_blob(files)
    return files


def _shape(cfg: dict, time_horizon: int | None, action_dim: int | None) -> tuple[int | None, int | None]:
    """The chunk shape from the config, filled in (never overridden) by the caller's."""
    out = []
    for key, given in (("time_horizon", time_horizon), ("action_dim", action_dim)):
        have = cfg.get(key)
        if have is not None and given is not None and int(have) != int(given):
            raise SpecMismatchError(f"tokenizer config has {key}={have}, expected {given}")
        out.append(int(have) if have is not None else (None if given is None else int(given)))
    return out[0], out[1]


def _alphabet_top(bpe: Tokenizer) -> int:
    """Largest k with chr(0) .. chr(k) all single-character tokens (the public fit's seeded alphabet)."""
    vocab = bpe.get_vocab()
    k = -1
    while chr(k + 1) in vocab:
        k += 1
    if k < 0:
        raise TokenizationError("byte-level BPE lacks chr(0): not seeded with the coefficient alphabet; "
                                "put max_token in its processor config")
    return k


def _load_byte_level(files: dict[str, bytes], config_name: str, cfg: dict, bpe: Tokenizer,
                     time_horizon: int | None, action_dim: int | None) -> FastTokenizer:
    """The public FAST processor's layout (see the module docstring)."""
    kind = decoder_kind(bpe.to_str())
    if kind != "ByteLevel":
        raise TokenizationError(f"tokenizer config has no 'format' (the public FAST layout) but its BPE decoder "
                                f"is {kind!r}, not ByteLevel")
    if json.loads(bpe.to_str()).get("model", {}).get("type") != "BPE":
        raise TokenizationError("the public FAST layout needs a BPE model")
    for name in (TOKENIZER_CONFIG, SPECIAL_TOKENS_MAP):
        if name in files:
            extra = json.loads(bytes(files[name]).decode())
            if not isinstance(extra, dict) or "auto_map" in extra:
                raise TokenizationError(f"{name} must be a JSON object that points at no code")
    missing = [k for k in ("scale", "min_token", "vocab_size") if cfg.get(k) is None]
    if missing:
        raise TokenizationError(f"{config_name} lacks {missing}")
    min_token = int(cfg["min_token"])
    max_token = int(cfg["max_token"]) if cfg.get("max_token") is not None else min_token + _alphabet_top(bpe)
    horizon, dim = _shape(cfg, time_horizon, action_dim)
    data = {n: bytes(files[n]) for n in files if n != fp.PROCESSOR_FILE}
    return ByteLevelFastTokenizer(bpe, scale=float(cfg["scale"]), min_token=min_token, max_token=max_token,
                                  time_horizon=horizon, action_dim=dim, vocab_size=int(cfg["vocab_size"]),
                                  config=cfg, files=data)


def load_blob(files: dict[str, bytes], *, time_horizon: int | None = None,
              action_dim: int | None = None) -> FastTokenizer:
    """Build a FastTokenizer from file name -> bytes, without touching the disk. Either layout
    (module docstring); `time_horizon`/`action_dim` fill a public config's null shape and must
    agree with a shape the config states (SpecMismatchError otherwise)."""
    _check_names(files)
    configs = [n for n in (fp.PROCESSOR_CONFIG, PREPROCESSOR_CONFIG) if n in files]
    if len(configs) != 1:
        raise TokenizationError(f"tokenizer files need exactly one of {fp.PROCESSOR_CONFIG}, {PREPROCESSOR_CONFIG}")
    if fp.TOKENIZER_FILE not in files:
        raise TokenizationError(f"tokenizer files lack {fp.TOKENIZER_FILE}")
    try:
        cfg = json.loads(files[configs[0]])
        if not isinstance(cfg, dict):
            raise TokenizationError(f"{configs[0]} is not a JSON object")
        bpe = Tokenizer.from_str(bytes(files[fp.TOKENIZER_FILE]).decode())
        if "format" not in cfg:
            return _load_byte_level(files, configs[0], cfg, bpe, time_horizon, action_dim)
        if cfg.get("format") != fp.FORMAT or configs[0] != fp.PROCESSOR_CONFIG:
            raise TokenizationError(f"tokenizer format {cfg.get('format')!r} in {configs[0]}, expected {fp.FORMAT!r}")
        horizon, dim = _shape(cfg, time_horizon, action_dim)
        tok = CharLevelFastTokenizer(bpe, scale=float(cfg["scale"]), min_token=int(cfg["min_token"]),
                                     max_token=int(cfg["max_token"]), time_horizon=horizon, action_dim=dim)
    except (TokenizationError, SpecMismatchError):
        raise
    except Exception as exc:  # json, tokenizers and int() raise assorted types
        raise TokenizationError(f"invalid tokenizer files: {type(exc).__name__}: {exc}") from exc
    if int(cfg.get("vocab_size", -1)) != tok.vocab_size:
        raise TokenizationError(f"processor_config says vocab_size {cfg.get('vocab_size')}, BPE has {tok.vocab_size}")
    return tok


def write_blob(files: dict[str, bytes], directory: str | Path) -> Path:
    """Write file name -> bytes into `directory` (validated first). The processor source written is
    always this package's own `fast_processor.py`, whatever the blob carries. A byte-level blob's
    data files are written as they came, except its config: written as processor_config.json with
    `auto_map` pointed at this package's processor (which reads byte-level tokenizers too) and
    `max_token` filled in, so `AutoProcessor` loads it without the sender's code."""
    tok = load_blob(files)
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    blob = tok._directory_files(files)
    # The processor file is code that AutoProcessor runs: always write our own, never the sender's.
    blob[fp.PROCESSOR_FILE] = resources.files("tokensteer_proto").joinpath("fast_processor.py").read_bytes()
    for name, data in blob.items():
        (root / name).write_bytes(bytes(data))
    return root
