"""Fuzz the decoder: random and mutated payloads either decode to a valid message or raise DecodeError.

Four generators x 2,500 payloads = 10,000 payloads. Each generator is seeded, so a failure names
the payload that failed and a rerun reproduces it. The payloads are drawn by a plain seeded
`random.Random`, not hypothesis: hypothesis spent ~95 % of this test's 24 s choosing examples
(cProfile) for payloads the decoder checks in 0.17 ms each, and nothing here needs shrinking —
the failing payload itself is printed.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Iterator

import msgpack
import pytest

from tokensteer_proto import codec
from tokensteer_proto.errors import DecodeError
from tokensteer_proto.messages import MESSAGE_TYPES
from tokensteer_proto.testing import sample_messages

PAYLOADS = 2_500
SAMPLES = sample_messages()
ENCODED = [codec.encode(m) for m in SAMPLES]
NDARRAY_DTYPES = ["<f8", "<f4", "|u1", "<i8", "|b1", "|O", ">f8", "bogus"]


def _leaf(rng: random.Random) -> object:
    kind = rng.randrange(6)
    if kind == 0:
        return None
    if kind == 1:
        return rng.random() < 0.5
    if kind == 2:
        return rng.choice([0, -1, 1, 2**63 - 1, -(2**63), 2**64 - 1, rng.randint(-(2**63), 2**64 - 1)])
    if kind == 3:
        return rng.choice([float("nan"), float("inf"), -float("inf"), 0.0, -0.0, 1e308, rng.uniform(-1e6, 1e6)])
    if kind == 4:
        return "".join(chr(rng.choice([rng.randrange(32, 127), rng.randrange(0x80, 0x3000)])) for _ in range(rng.randrange(21)))
    return rng.randbytes(rng.randrange(65))


def _tree(rng: random.Random, depth: int = 0) -> object:
    """A random msgpack-able value: leaves, lists and string-keyed maps up to three levels deep."""
    kind = rng.randrange(4) if depth < 3 else 0
    if kind <= 1:
        return _leaf(rng)
    if kind == 2:
        return [_tree(rng, depth + 1) for _ in range(rng.randrange(5))]
    return {_leaf_text(rng): _tree(rng, depth + 1) for _ in range(rng.randrange(5))}


def _leaf_text(rng: random.Random) -> str:
    return "".join(chr(rng.randrange(32, 127)) for _ in range(rng.randrange(9)))


def _fake_ndarray(rng: random.Random) -> dict:
    """The codec's array envelope with a random dtype, shape and buffer (most of them inconsistent)."""
    return {"__nd__": rng.choice(NDARRAY_DTYPES), "s": [rng.randint(-2, 600) for _ in range(rng.randrange(5))],
            "b": rng.randbytes(rng.randrange(257))}


def random_bytes(rng: random.Random) -> tuple[bytes, type]:
    return rng.randbytes(rng.randrange(2049)), rng.choice(MESSAGE_TYPES)


def mutated_bytes(rng: random.Random) -> tuple[bytes, type]:
    """A valid message with up to 8 bytes overwritten, sometimes cut short."""
    index = rng.randrange(len(ENCODED))
    data = bytearray(ENCODED[index])
    for _ in range(rng.randint(1, 8)):
        data[rng.randrange(len(data))] = rng.randrange(256)
    cut = rng.randrange(4)
    if cut:
        data = data[: len(data) * cut // 4]
    return bytes(data), type(SAMPLES[index])


def mutated_fields(rng: random.Random) -> tuple[bytes, type]:
    """A valid message with one field replaced by a random value or a malformed array."""
    index = rng.randrange(len(SAMPLES))
    env = msgpack.unpackb(ENCODED[index], raw=False)
    body = env["m"]
    body[rng.choice(sorted(body))] = _fake_ndarray(rng) if rng.random() < 0.3 else _tree(rng)
    return msgpack.packb(env, use_bin_type=True), type(SAMPLES[index])


def random_structures(rng: random.Random) -> tuple[bytes, type]:
    """An envelope around a random body: mostly a map of the type's own field names (a random subset,
    now and then a stranger) to random values, sometimes any value; now and then the type name
    itself is a random value (a list there once raised TypeError inside the decoder)."""
    model = rng.choice(MESSAGE_TYPES)
    if rng.random() < 0.2:
        body = _tree(rng)
    else:
        names = [n for n in model.model_fields if rng.random() < 0.8] + ([_leaf_text(rng)] if rng.random() < 0.2 else [])
        body = {n: _fake_ndarray(rng) if rng.random() < 0.1 else _tree(rng) for n in names}
    name = model.TYPE if rng.random() < 0.9 else _tree(rng)
    return msgpack.packb({"t": name, "m": body}, use_bin_type=True), model


def payloads(generate: Callable[[random.Random], tuple[bytes, type]], seed: int) -> Iterator[tuple[bytes, type]]:
    rng = random.Random(seed)
    for _ in range(PAYLOADS):
        yield generate(rng)


@pytest.mark.parametrize("seed,generate", list(enumerate([random_bytes, mutated_bytes, mutated_fields, random_structures])),
                         ids=lambda v: v.__name__ if callable(v) else None)
def test_fuzzed_payloads_decode_or_raise_decode_error(seed, generate):
    """Together 4 x 2,500 = 10,000 payloads, each either a valid message or a DecodeError."""
    checked = accepted = 0
    for payload, model in payloads(generate, seed):
        checked += 1
        try:
            message = codec.decode(payload, model)
        except DecodeError:
            continue
        except Exception as e:  # anything else is a decoder bug: name the payload that found it
            raise AssertionError(f"{type(e).__name__} on {model.__name__} payload {payload!r}") from e
        # anything accepted must be a fully valid message that survives a round trip
        accepted += 1
        assert type(message) is model, payload
        model.model_validate(message.model_dump())
        assert codec.decode(codec.encode(message), model).model_dump().keys() == message.model_dump().keys(), payload
    assert checked == PAYLOADS
    if generate is mutated_bytes:
        assert accepted > 0  # some mutations land in values the schema allows: the generator reaches valid messages
