"""msgpack wire codec: explicit numpy packing, a hard size limit, no pickle, no ext types.

A payload is a msgpack map `{"t": type name, "m": fields}`. numpy arrays inside are maps
`{"__nd__": dtype string, "s": shape, "b": raw little-endian bytes}`; only the dtypes in
`arrays.ALLOWED_DTYPES` are accepted. Anything malformed raises `DecodeError` — nothing else.
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import ValidationError

from .arrays import ALLOWED_DTYPES
from .errors import DecodeError
from .messages import MESSAGE_TYPES, Message

MAX_MESSAGE_BYTES = 4 * 1024 * 1024
"""Hard limit on one payload, both ways (two 512x512 RGB images fit with room to spare)."""

_ND = "__nd__"
_MAX_DEPTH = 16
_BY_TYPE: dict[str, type[Message]] = {m.TYPE: m for m in MESSAGE_TYPES}

M = TypeVar("M", bound=Message)


def _pack(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        if value.dtype not in ALLOWED_DTYPES:
            raise TypeError(f"dtype {value.dtype} cannot cross the wire")
        data = np.ascontiguousarray(value, dtype=value.dtype.newbyteorder("<"))
        return {_ND: data.dtype.str, "s": list(value.shape), "b": data.tobytes()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _pack(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_pack(v) for v in value]
    return value


def encode(message: Message) -> bytes:
    """Serialise a message. Raises ValueError if it would exceed MAX_MESSAGE_BYTES."""
    payload = msgpack.packb({"t": message.TYPE, "m": _pack(message.model_dump())}, use_bin_type=True)
    if len(payload) > MAX_MESSAGE_BYTES:
        raise ValueError(f"{message.TYPE} is {len(payload)} bytes, over the {MAX_MESSAGE_BYTES}-byte limit")
    return payload


def _unpack_array(node: dict) -> np.ndarray:
    if set(node) != {_ND, "s", "b"}:
        raise DecodeError(f"array node has keys {sorted(map(str, node))}")
    dtype_str, shape, raw = node[_ND], node["s"], node["b"]
    if not isinstance(dtype_str, str) or not isinstance(raw, bytes) or not isinstance(shape, list):
        raise DecodeError("array node has wrong field types")
    try:
        dtype = np.dtype(dtype_str)
    except TypeError as exc:
        raise DecodeError(f"unknown dtype {dtype_str!r}") from exc
    if dtype.newbyteorder("=") not in ALLOWED_DTYPES or dtype.byteorder == ">":
        raise DecodeError(f"dtype {dtype_str!r} is not allowed")
    if len(shape) > 4 or not all(type(n) is int and 0 <= n <= MAX_MESSAGE_BYTES for n in shape):
        raise DecodeError(f"bad array shape {shape!r}")
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if count * dtype.itemsize != len(raw):
        raise DecodeError(f"array of shape {shape} and dtype {dtype_str} needs {count * dtype.itemsize} bytes, got {len(raw)}")
    return np.frombuffer(raw, dtype=dtype).astype(dtype.newbyteorder("="), copy=True).reshape(shape)


def _unpack(value: Any, depth: int = 0) -> Any:
    if depth > _MAX_DEPTH:
        raise DecodeError("payload nested too deeply")
    if isinstance(value, dict):
        if _ND in value:
            return _unpack_array(value)
        return {k: _unpack(v, depth + 1) for k, v in value.items()}
    if isinstance(value, list):
        return [_unpack(v, depth + 1) for v in value]
    return value


def _no_ext(code: int, data: bytes) -> Any:
    raise DecodeError(f"msgpack ext type {code} is not allowed")


def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """Parse and validate a payload as `expected`. Raises DecodeError for anything malformed."""
    raw = bytes(payload)
    if len(raw) > MAX_MESSAGE_BYTES:
        raise DecodeError(f"payload of {len(raw)} bytes is over the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        envelope = msgpack.unpackb(
            raw, raw=False, strict_map_key=True, ext_hook=_no_ext, use_list=True
        )
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises a zoo of ValueError/TypeError/ExtraData/UnpackException
        raise DecodeError(f"not valid msgpack: {type(exc).__name__}: {exc}") from exc
    if not isinstance(envelope, dict) or set(envelope) != {"t", "m"} or not isinstance(envelope["m"], dict) \
            or not isinstance(envelope["t"], str):  # a list as type name once raised TypeError (found by the fuzz test)
        raise DecodeError("payload is not a {t: str, m: map} envelope")
    if envelope["t"] != expected.TYPE:
        known = envelope["t"] if envelope["t"] in _BY_TYPE else "unknown type"
        raise DecodeError(f"expected {expected.TYPE}, got {known!r}")
    try:
        return expected.model_validate(_unpack(envelope["m"]))
    except ValidationError as exc:
        raise DecodeError(f"invalid {expected.TYPE}: {exc.error_count()} error(s): {exc.errors()[0]['msg']}") from exc
    except (TypeError, ValueError, OverflowError, RecursionError) as exc:
        raise DecodeError(f"invalid {expected.TYPE}: {type(exc).__name__}: {exc}") from exc
