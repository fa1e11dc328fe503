"""The FAST action tokenizer: the action-token contract shared by kinematics and policy.

`FastTokenizer.fit(chunks, scale, vocab_size)` learns a BPE vocabulary over quantised DCT
coefficients (see `fast_processor` for the math). `encode` and `decode` are strict: a chunk
whose coefficients fall outside the alphabet, or ids that do not decode to exactly H x D
coefficients, raise `TokenizationError` — nothing is clipped, padded or zero-filled unless
`relaxed=True` is asked for (analysis only).

`save(dir)` writes a directory that both `FastTokenizer.load(dir)` and
`transformers.AutoProcessor.from_pretrained(dir, trust_remote_code=True)` (hence LeRobot's
pi0-FAST) read; `to_blob`/`load_blob` carry it as `PolicySpec.tokenizer_files`.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path

import numpy as np
from tokenizers import Tokenizer, decoders, models, trainers

from . import fast_processor as fp
from .errors import SpecMismatchError, TokenizationError

BLOB_FILES = (fp.PROCESSOR_CONFIG, fp.TOKENIZER_FILE, fp.PROCESSOR_FILE)
"""The files of a tokenizer directory, and the only names `load_blob`/`write_blob` accept."""
MAX_BLOB_BYTES = 2 * 1024 * 1024


class FastTokenizer:
    """A fitted FAST tokenizer for H x D chunks (values normally normalised into [-1, 1])."""

    def __init__(self, bpe: Tokenizer, *, scale: float, min_token: int, max_token: int,
                 time_horizon: int, action_dim: int) -> None:
        if not (scale > 0 and math.isfinite(scale)) or min_token > 0 or max_token < 0:
            raise TokenizationError(f"bad tokenizer parameters: scale={scale}, tokens [{min_token}, {max_token}]")
        if time_horizon < 1 or action_dim < 1:
            raise TokenizationError(f"bad chunk shape ({time_horizon}, {action_dim})")
        self.bpe = bpe
        self.scale = float(scale)
        self.min_token = int(min_token)
        self.max_token = int(max_token)
        self.time_horizon = int(time_horizon)
        self.action_dim = int(action_dim)
        alphabet = self.max_token - self.min_token + 1
        codes: list[np.ndarray] = []
        for i in range(bpe.get_vocab_size()):
            text = bpe.id_to_token(i)
            if not text:
                raise TokenizationError(f"BPE vocabulary has no token for id {i}")
            values = fp.from_text(text, 0)
            if values.min() < 0 or values.max() >= alphabet:
                raise TokenizationError(f"token {i} holds characters outside the {alphabet}-symbol alphabet")
            codes.append(values + self.min_token)
        self._codes = codes
        self._counts = np.array([c.shape[0] for c in codes], dtype=np.int64)

    # ----------------------------------------------------------------- fitting
    @classmethod
    def fit(cls, chunks: np.ndarray, scale: float = 10.0, vocab_size: int = 1024, *,
            bound: float = 1.0, min_frequency: int = 2) -> FastTokenizer:
        """Fit BPE on `chunks` (N, H, D). The alphabet covers every coefficient seen in the data
        and every coefficient any chunk with |values| <= `bound` can produce (|c| <= bound*sqrt(H)*scale),
        so every normalised chunk is encodable. `vocab_size` must exceed the alphabet size."""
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
        return cls(bpe, scale=scale, min_token=lo, max_token=hi, time_horizon=horizon, action_dim=dim)

    # ------------------------------------------------------------- properties
    @property
    def vocab_size(self) -> int:
        """Number of FAST token ids (0 .. vocab_size-1)."""
        return len(self._codes)

    def coefficient_counts(self) -> np.ndarray:
        """(vocab_size,) int64: how many DCT coefficients each token id expands to."""
        return self._counts.copy()

    def token_coefficients(self, token_id: int) -> np.ndarray:
        """The quantised coefficients (already shifted back by min_token) token `token_id` stands for."""
        if not 0 <= token_id < self.vocab_size:
            raise TokenizationError(f"token id {token_id} outside [0, {self.vocab_size})")
        return self._codes[token_id].copy()

    # ------------------------------------------------------- encode / decode
    def _check_shape(self, chunk: np.ndarray) -> None:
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
        text = fp.to_text(self.coefficients(chunk), self.min_token)
        return np.asarray(self.bpe.encode(text).ids, dtype=np.int64)

    def decode_coefficients(self, ids: np.ndarray | list[int], horizon: int | None = None,
                            dim: int | None = None, *, relaxed: bool = False) -> np.ndarray:
        """Ids -> (H, D) integer coefficients. Strict unless `relaxed` (then unknown ids are
        dropped and the coefficients truncated/zero-padded to H*D, as LeRobot's relaxed mode)."""
        horizon = self.time_horizon if horizon is None else int(horizon)
        dim = self.action_dim if dim is None else int(dim)
        arr = np.asarray(ids)
        if arr.ndim != 1 or (arr.size and arr.dtype.kind not in "iu"):
            raise TokenizationError(f"ids must be a flat integer sequence, got dtype {arr.dtype} shape {arr.shape}")
        bad = (arr < 0) | (arr >= self.vocab_size)
        if bad.any():
            if not relaxed:
                raise TokenizationError(f"unknown token id(s) {arr[bad][:5].tolist()} (vocab {self.vocab_size})")
            arr = arr[~bad]
        n = horizon * dim
        parts = [self._codes[i] for i in arr.tolist()]
        flat = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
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
    def config(self) -> dict:
        """The processor_config.json contents."""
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
        """The tokenizer directory as file name -> bytes (for `PolicySpec.tokenizer_files`)."""
        source = resources.files("tokensteer_proto").joinpath("fast_processor.py").read_bytes()
        return {
            fp.PROCESSOR_CONFIG: json.dumps(self.config(), indent=2).encode(),
            fp.TOKENIZER_FILE: self.bpe.to_str().encode(),
            fp.PROCESSOR_FILE: source,
        }

    def save(self, directory: str | Path) -> Path:
        """Write the directory (created if missing) that `load` and `AutoProcessor` read."""
        return write_blob(self.to_blob(), directory)

    @classmethod
    def load(cls, directory: str | Path) -> FastTokenizer:
        """Read a directory written by `save`."""
        root = Path(directory)
        files = {}
        for name in (fp.PROCESSOR_CONFIG, fp.TOKENIZER_FILE):
            try:
                files[name] = (root / name).read_bytes()
            except OSError as exc:
                raise TokenizationError(f"tokenizer directory {root} lacks {name}: {exc}") from exc
        return load_blob(files)

    def fingerprint(self) -> str:
        """Short hash of the config and vocabulary (equal tokenizers, equal fingerprints)."""
        import hashlib

        h = hashlib.sha256(json.dumps(self.config(), sort_keys=True).encode() + self.bpe.to_str().encode())
        return h.hexdigest()[:16]


def _check_names(files: dict[str, bytes]) -> None:
    unknown = sorted(set(files) - set(BLOB_FILES))
    if unknown:
        raise TokenizationError(f"unexpected tokenizer file(s) {unknown}; allowed: {list(BLOB_FILES)}")
    for name, data in files.items():
        if not isinstance(data, (bytes, bytearray)) or len(data) > MAX_BLOB_BYTES:
            raise TokenizationError(f"tokenizer file {name} is not bytes or is over {MAX_BLOB_BYTES} bytes")


def to_blob(directory: str | Path) -> dict[str, bytes]:
    """Read a saved tokenizer directory into file name -> bytes (validated by loading it)."""
    root = Path(directory)
    files = {name: (root / name).read_bytes() for name in BLOB_FILES if (root / name).is_file()}
    load_blob(files)
    return files


def load_blob(files: dict[str, bytes]) -> FastTokenizer:
    """Build a FastTokenizer from file name -> bytes, without touching the disk."""
    _check_names(files)
    for name in (fp.PROCESSOR_CONFIG, fp.TOKENIZER_FILE):
        if name not in files:
            raise TokenizationError(f"tokenizer files lack {name}")
    try:
        cfg = json.loads(files[fp.PROCESSOR_CONFIG])
        if cfg.get("format") != fp.FORMAT:
            raise TokenizationError(f"tokenizer format {cfg.get('format')!r}, expected {fp.FORMAT!r}")
        bpe = Tokenizer.from_str(bytes(files[fp.TOKENIZER_FILE]).decode())
        tok = FastTokenizer(bpe, scale=float(cfg["scale"]), min_token=int(cfg["min_token"]),
                            max_token=int(cfg["max_token"]), time_horizon=int(cfg["time_horizon"]),
                            action_dim=int(cfg["action_dim"]))
    except TokenizationError:
        raise
    except Exception as exc:  # json, tokenizers and int() raise assorted types
        raise TokenizationError(f"invalid tokenizer files: {type(exc).__name__}: {exc}") from exc
    if int(cfg.get("vocab_size", -1)) != tok.vocab_size:
        raise TokenizationError(f"processor_config says vocab_size {cfg.get('vocab_size')}, BPE has {tok.vocab_size}")
    return tok


def write_blob(files: dict[str, bytes], directory: str | Path) -> Path:
    """Write file name -> bytes into `directory` (validated first). The processor source written is
    always this package's own `fast_processor.py`, whatever the blob carries."""
    load_blob(files)
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    blob = {name: files[name] for name in (fp.PROCESSOR_CONFIG, fp.TOKENIZER_FILE)}
    # The processor file is code that AutoProcessor runs: always write our own, never the sender's.
    blob[fp.PROCESSOR_FILE] = resources.files("tokensteer_proto").joinpath("fast_processor.py").read_bytes()
    for name, data in blob.items():
        (root / name).write_bytes(bytes(data))
    return root
