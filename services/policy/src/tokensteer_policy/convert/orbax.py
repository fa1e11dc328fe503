"""Read (and, for tests and benchmarks, write) an openpi orbax `params/` tree without JAX.

openpi saves its parameters as an orbax PyTree checkpoint: one OCDBT key-value store holding a
zarr v2 array per leaf, named by the leaf's path joined with dots
(`params.PaliGemma.llm.layers.attn.q_einsum.w`; checkpoints written by openpi's training add a
trailing `.value`). tensorstore reads that directly, one array at a time.

`OrbaxTree` lists the leaves with their shapes and dtypes (metadata only) and reads one leaf, or
one index along its first axis, as float32. A shared chunk cache sized to the largest chunk makes
per-layer reads of a scanned leaf decode its chunk once, so at most one decoded chunk is held.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from .errors import ConversionError

ROOT_PREFIXES = ("params.", "PaliGemma.")
"""Leading path parts every openpi π0-FAST leaf has (stripped from leaf names)."""
VALUE_SUFFIX = ".value"
"""Trailing path part of checkpoints written by openpi's training (`nnx.State`)."""


@dataclass(frozen=True)
class Leaf:
    """One array of the tree: its name (`llm/layers/attn/q_einsum/w`), on-disk key, shape, dtype."""

    name: str
    key: str
    shape: tuple[int, ...]
    dtype: str
    chunk_bytes: int


def leaf_name(key: str) -> str:
    """`params.PaliGemma.llm.embedder.input_embedding[.value]` -> `llm/embedder/input_embedding`."""
    name = key
    for prefix in ROOT_PREFIXES:
        name = name.removeprefix(prefix)
    return name.removesuffix(VALUE_SUFFIX).replace(".", "/")


def _ts():
    try:
        import tensorstore as ts
    except ImportError as exc:  # a locked dependency of tokensteer-policy; only a broken install lacks it
        raise ConversionError("reading openpi checkpoints needs the `tensorstore` package") from exc
    return ts


def _kvstore(params: Path) -> dict:
    return {"driver": "ocdbt", "base": f"file://{params.resolve()}"}


class OrbaxTree:
    """The leaves of an openpi `params/` directory (an orbax OCDBT + zarr checkpoint)."""

    def __init__(self, params: str | Path) -> None:
        ts = _ts()
        self.path = Path(params)
        if not (self.path / "manifest.ocdbt").is_file():
            raise ConversionError(f"{self.path} is not an orbax OCDBT checkpoint (no manifest.ocdbt): "
                                  "point at the directory holding openpi's params/ and assets/")
        try:
            keys = [k.decode() for k in ts.KvStore.open(_kvstore(self.path)).result().list().result()]
        except Exception as exc:  # tensorstore raises ValueError/RuntimeError subclasses on bad data
            raise ConversionError(f"cannot list {self.path}: {exc}") from exc
        arrays = sorted({k.rsplit("/", 1)[0] for k in keys if k.endswith("/.zarray")})
        if not arrays:
            raise ConversionError(f"{self.path} holds no zarr arrays")
        self._context = None
        leaves: dict[str, Leaf] = {}
        for key in arrays:
            meta = self._open(key, cache_bytes=0)
            dtype = meta.dtype.name
            if dtype not in ("float32", "bfloat16", "float16", "float64"):
                raise ConversionError(f"leaf {key} has dtype {dtype}; expected float32 or bfloat16")
            chunk = meta.chunk_layout.read_chunk.shape or meta.shape
            item = np.dtype("float32").itemsize if dtype == "float32" else 2 if dtype in ("bfloat16", "float16") else 8
            name = leaf_name(key)
            if name in leaves:
                raise ConversionError(f"two arrays map to leaf {name}: {leaves[name].key} and {key}")
            leaves[name] = Leaf(name, key, tuple(int(s) for s in meta.shape), dtype,
                                int(np.prod(chunk, dtype=np.int64)) * item)
        self.leaves: Mapping[str, Leaf] = leaves
        cache = max(leaf.chunk_bytes for leaf in leaves.values())
        self._context = ts.Context({"cache_pool": {"total_bytes_limit": int(cache * 1.05) + (1 << 20)}})

    def _open(self, key: str, cache_bytes: int | None = None):
        ts = _ts()
        spec = {"driver": "zarr", "kvstore": {**_kvstore(self.path), "path": key}, "open": True}
        if cache_bytes is not None or self._context is None:
            return ts.open(spec, read=True).result()
        return ts.open(spec, read=True, context=self._context).result()

    def names(self) -> list[str]:
        """Every leaf name, sorted."""
        return sorted(self.leaves)

    def shape(self, name: str) -> tuple[int, ...]:
        """The on-disk shape of leaf `name` (metadata only)."""
        return self._leaf(name).shape

    def _leaf(self, name: str) -> Leaf:
        try:
            return self.leaves[name]
        except KeyError:
            raise ConversionError(f"the checkpoint has no leaf {name} (it has {len(self.leaves)}: "
                                  f"{', '.join(sorted(self.leaves)[:6])}, ...)") from None

    def read(self, name: str, index: int | None = None) -> np.ndarray:
        """Leaf `name` (or its slice `[index]` along the first axis) as a float32 numpy array."""
        leaf = self._leaf(name)
        try:
            arr = self._open(leaf.key)
            data = arr[index] if index is not None else arr
            out = np.asarray(data.read().result())
        except Exception as exc:
            raise ConversionError(f"cannot read {leaf.key}: {exc}") from exc
        return out if out.dtype == np.float32 else out.astype(np.float32)


def create_leaf(params: str | Path, name: str, shape: Sequence[int], *, dtype: str = "float32",
                training_keys: bool = False, chunk_rows: int | None = None, context=None):
    """Create one leaf of an orbax-style OCDBT + zarr v2 tree (zstd) and return it as a writable
    tensorstore array (write it whole or slice by slice). `dtype` is the on-disk dtype (`float32`
    or `bfloat16`); `training_keys` adds the `.value` suffix of training-written checkpoints;
    `chunk_rows` chunks the first axis (default: one chunk, as a single-device save writes)."""
    ts = _ts()
    root = Path(params)
    root.mkdir(parents=True, exist_ok=True)
    key = "params.PaliGemma." + name.replace("/", ".") + (VALUE_SUFFIX if training_keys else "")
    chunks = list(shape)
    if chunk_rows and chunks:
        chunks[0] = min(chunk_rows, chunks[0])
    zdtype = {"float32": "<f4", "bfloat16": "bfloat16"}[dtype]
    spec = {"driver": "zarr", "kvstore": {**_kvstore(root), "path": key},
            "metadata": {"shape": list(shape), "chunks": chunks, "dtype": zdtype,
                         "compressor": {"id": "zstd", "level": 1}, "dimension_separator": "."}}
    return ts.open(spec, create=True, context=context if context is not None else ts.Context()).result()


def on_disk(value: np.ndarray, dtype: str) -> np.ndarray:
    """`value` in the on-disk dtype (`float32` or `bfloat16`, via ml_dtypes)."""
    if dtype == "bfloat16":
        import ml_dtypes

        return np.asarray(value, dtype=np.float32).astype(ml_dtypes.bfloat16)
    return np.asarray(value, dtype=np.float32)


def write_tree(params: str | Path, arrays: Iterable[tuple[str, np.ndarray]], *, dtype: str = "float32",
               training_keys: bool = False, chunk_rows: int | None = None) -> Path:
    """Write `(leaf name, array)` pairs as the on-disk form of openpi's `params/` (see `create_leaf`):
    for tests and benchmarks that need a checkpoint of their own shape."""
    context = _ts().Context()
    for name, value in arrays:
        arr = create_leaf(params, name, np.shape(value), dtype=dtype, training_keys=training_keys,
                          chunk_rows=chunk_rows, context=context)
        arr.write(on_disk(value, dtype)).result()
    return Path(params)
