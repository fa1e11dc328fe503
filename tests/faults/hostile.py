"""Malformed and hostile payloads for a key that expects one message type.

Every payload here must be refused by the codec (`DecodeError`): random bytes, valid msgpack of
the wrong shape, another message type, the right type with a broken field (NaN/inf, wrong
schema version, unknown field, bad seq, array bytes that do not match the shape, a disallowed
dtype, an absurd shape, nesting bombs) — and, separately, payloads at or over the size limit.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import msgpack
import numpy as np

from tokensteer_proto import codec
from tokensteer_proto.messages import Message
from tokensteer_proto.testing import sample_messages

SAMPLES = sample_messages(sender="hostile")


def _fields(model: type[Message]) -> dict:
    sample = next(m for m in SAMPLES if type(m) is model)
    return msgpack.unpackb(codec.encode(sample), raw=False)["m"]


def _pack(type_name: object, fields: object) -> bytes:
    return msgpack.packb({"t": type_name, "m": fields}, use_bin_type=True)


def mutations(model: type[Message]) -> list[tuple[str, bytes]]:
    """One broken payload of `model` per kind of breakage."""
    good = _fields(model)
    out: list[tuple[str, bytes]] = []

    def broken(kind: str, **changes: object) -> None:
        out.append((kind, _pack(model.TYPE, {**good, **changes})))

    broken("schema_version", schema_version=2)
    broken("nan_stamp", stamp=math.nan)
    broken("inf_stamp", stamp=math.inf)
    broken("negative_seq", seq=-1)
    broken("huge_seq", seq=2**64 - 1)
    broken("unknown_field", injected=1)
    broken("bad_sender", sender="../../etc/passwd")
    for name, value in good.items():
        if isinstance(value, float):
            broken(f"nan_{name}", **{name: math.nan})
        if isinstance(value, dict) and "__nd__" in value:
            broken(f"short_bytes_{name}", **{name: {**value, "b": value["b"][:-1]}})
            broken(f"object_dtype_{name}", **{name: {**value, "__nd__": "|O"}})
            broken(f"absurd_shape_{name}", **{name: {**value, "s": [2**31, 2**31]}})
            if value["__nd__"].endswith("f8"):
                nan = np.full(int(np.prod(value["s"])), np.nan).astype("<f8").tobytes()
                broken(f"nan_array_{name}", **{name: {**value, "b": nan}})
    missing = dict(good)
    missing.pop(next(iter(k for k in good if k not in ("schema_version",))))
    out.append(("missing_field", _pack(model.TYPE, missing)))
    nested: object = 0
    for _ in range(200):
        nested = [nested]
    out.append(("nesting_bomb", _pack(model.TYPE, {**good, "sender": nested})))
    out.append(("list_type_name", _pack([model.TYPE], good)))
    out.append(("no_envelope", msgpack.packb(good)))
    other = next(m for m in SAMPLES if type(m) is not model)
    out.append((f"wrong_type_{other.TYPE}", codec.encode(other)))
    out.append(("ext_type", _pack(model.TYPE, msgpack.ExtType(42, b"pickle?"))))
    return out


def payloads(model: type[Message], n: int, seed: int) -> Iterator[tuple[str, bytes]]:
    """`n` payloads that must all be refused: the mutations in turn, then random bytes."""
    rng = np.random.default_rng(seed)
    fixed = mutations(model)
    for i in range(n):
        if i % 2 == 0:
            yield fixed[(i // 2) % len(fixed)]
        else:
            size = int(rng.integers(1, 2048))  # (an empty payload is a valid bodiless query)
            raw = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
            yield "random_bytes", b"\x82\xa1t" + raw if i % 4 == 1 else raw  # half start like an envelope


def oversized() -> bytes:
    """One byte over the limit: refused before it is even queued."""
    return b"\x00" * (codec.MAX_MESSAGE_BYTES + 1)


def at_limit(model: type[Message]) -> bytes:
    """A payload of exactly the size limit that decodes to nothing valid (a max-size flood)."""
    head = _pack(model.TYPE, {"sender": b""})
    filler = codec.MAX_MESSAGE_BYTES - len(head) - 8
    payload = _pack(model.TYPE, {"sender": b"x" * filler})
    return payload + b"\x00" * (codec.MAX_MESSAGE_BYTES - len(payload))
