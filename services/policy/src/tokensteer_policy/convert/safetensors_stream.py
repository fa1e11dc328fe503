"""Write a `.safetensors` file one tensor at a time, and read its header back.

The format is an 8-byte little-endian header length, a JSON header (`{key: {dtype, shape,
data_offsets}}`, padded with spaces to a multiple of 8) and the tensors' bytes back to back. As
every shape is known before any tensor is read, the header is written first and each tensor is
appended as it is made: the whole model is never in memory.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import BinaryIO, Mapping, Sequence

import numpy as np

from .errors import ConversionError

DTYPES = {"float32": ("F32", 4), "bfloat16": ("BF16", 2)}


def _np_dtype(dtype: str):
    if dtype == "bfloat16":
        import ml_dtypes

        return np.dtype(ml_dtypes.bfloat16)
    return np.dtype(dtype)


class StreamWriter:
    """Writes the tensors `layout` names (key -> shape), in that order, all of dtype `dtype`."""

    def __init__(self, path: str | Path, layout: Sequence[tuple[str, tuple[int, ...]]], dtype: str = "float32",
                 metadata: Mapping[str, str] | None = None) -> None:
        if dtype not in DTYPES:
            raise ConversionError(f"output dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        tag, size = DTYPES[dtype]
        self.dtype = _np_dtype(dtype)
        self._order = [k for k, _ in layout]
        self._shapes = dict(layout)
        header: dict[str, object] = {"__metadata__": dict(metadata or {"format": "pt"})}
        offset = 0
        for key, shape in layout:
            nbytes = int(np.prod(shape, dtype=np.int64)) * size
            header[key] = {"dtype": tag, "shape": list(shape), "data_offsets": [offset, offset + nbytes]}
            offset += nbytes
        raw = json.dumps(header, separators=(",", ":")).encode()
        raw += b" " * (-len(raw) % 8)
        self.total_bytes = 8 + len(raw) + offset
        self._file: BinaryIO = open(path, "wb")  # noqa: SIM115 - closed by close()/the context manager
        self._file.write(struct.pack("<Q", len(raw)) + raw)
        self._next = 0

    def write(self, key: str, value: np.ndarray) -> None:
        """Append tensor `key` (the next in the layout, of its shape)."""
        if self._next >= len(self._order) or self._order[self._next] != key:
            want = self._order[self._next] if self._next < len(self._order) else "nothing"
            raise ConversionError(f"tensor {key} written out of order (expected {want})")
        if tuple(value.shape) != tuple(self._shapes[key]):
            raise ConversionError(f"tensor {key} has shape {tuple(value.shape)}, the layout says {self._shapes[key]}")
        arr = np.ascontiguousarray(value.astype(self.dtype, copy=False))
        self._file.write(memoryview(arr).cast("B"))
        self._next += 1

    def close(self) -> None:
        """Close the file; raise ConversionError when tensors of the layout were never written."""
        self._file.close()
        if self._next != len(self._order):
            raise ConversionError(f"only {self._next} of {len(self._order)} tensors were written")

    def __enter__(self) -> StreamWriter:
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()
        else:
            self._file.close()


def read_header(path: str | Path) -> dict[str, tuple[str, tuple[int, ...]]]:
    """`{key: (dtype tag, shape)}` of a safetensors file, read from its header only."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
    header.pop("__metadata__", None)
    return {k: (v["dtype"], tuple(v["shape"])) for k, v in header.items()}
