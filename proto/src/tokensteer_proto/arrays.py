"""Bounded, typed numpy array fields for pydantic models.

`Array(dtype, shape)` is a type annotation: `shape` entries are ints (fixed) or None (any length,
up to `max_len`). Values are converted to the declared dtype only when that cast is safe (never
from strings, objects or floats to ints), shape-checked, checked finite (`allow_nan`: NaN may
stand for "undefined", infinity never), and frozen read-only.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import GetCoreSchemaHandler
from pydantic_core import PydanticCustomError, core_schema

ALLOWED_DTYPES = frozenset(np.dtype(d) for d in ("bool", "uint8", "int32", "int64", "float32", "float64"))
"""The only dtypes that ever cross the wire."""


class _ArraySpec:
    def __init__(self, dtype: str, shape: tuple[int | None, ...], max_len: int, allow_nan: bool = False) -> None:
        self.dtype = np.dtype(dtype)
        self.allow_nan = allow_nan
        if self.dtype not in ALLOWED_DTYPES:
            raise ValueError(f"dtype {self.dtype} is not in the wire allowlist")
        self.shape = shape
        self.max_len = max_len

    def validate(self, value: Any) -> np.ndarray:
        if isinstance(value, (list, tuple)):
            value = np.asarray(value)
        if not isinstance(value, np.ndarray):
            raise PydanticCustomError("array_type", "expected a numpy array, got {t}", {"t": type(value).__name__})
        if value.dtype != self.dtype:
            if not np.can_cast(value.dtype, self.dtype, casting="same_kind") or value.dtype.kind in "OSUV":
                raise PydanticCustomError(
                    "array_dtype", "expected dtype {want}, got {got}", {"want": str(self.dtype), "got": str(value.dtype)}
                )
            value = value.astype(self.dtype)
        if value.ndim != len(self.shape):
            raise PydanticCustomError("array_shape", "expected {n} dims, got shape {s}", {"n": len(self.shape), "s": value.shape})
        for want, got in zip(self.shape, value.shape):
            if (want is not None and got != want) or got > self.max_len:
                raise PydanticCustomError(
                    "array_shape", "shape {s} does not fit {spec} (max {m} per axis)",
                    {"s": value.shape, "spec": self.shape, "m": self.max_len},
                )
        if self.dtype.kind == "f" and not np.all(np.isfinite(value)):
            if not self.allow_nan or np.any(np.isinf(value)):
                raise PydanticCustomError("array_finite", "array holds NaN or infinity" if not self.allow_nan
                                          else "array holds infinity", {})
        value = np.array(value, copy=True, order="C")
        value.flags.writeable = False
        return value

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self.validate, serialization=core_schema.plain_serializer_function_ser_schema(lambda v: v)
        )


def Array(dtype: str, shape: tuple[int | None, ...], max_len: int = 4096, *, allow_nan: bool = False) -> Any:
    """Annotation for a numpy array field of `dtype` and `shape` (None = free axis, at most `max_len`);
    `allow_nan` for a float field whose NaN means "undefined" (never for one that drives motion)."""
    return Annotated[np.ndarray, _ArraySpec(dtype, shape, max_len, allow_nan)]
