"""Fuzz the decoder: random and mutated payloads either decode to a valid message or raise DecodeError.

Four hypothesis strategies x 2,500 examples = 10,000 payloads; each test checks that its own
2,500 ran (no test depends on another having run first).
"""

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tokensteer_proto import codec
from tokensteer_proto.errors import DecodeError
from tokensteer_proto.messages import MESSAGE_TYPES
from tokensteer_proto.testing import sample_messages

EXAMPLES = 2_500
SAMPLES = sample_messages()
ENCODED = [codec.encode(m) for m in SAMPLES]
SEEN = {"payloads": 0, "accepted": 0}
"""Payloads checked so far in this process (each test looks at its own increment)."""
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)

leaves = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20), st.binary(max_size=64),
)
trees = st.recursive(leaves, lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4), max_leaves=12)


def _check(payload: bytes, model) -> None:
    SEEN["payloads"] += 1
    try:
        message = codec.decode(payload, model)
    except DecodeError:
        return
    # Anything accepted must be a fully valid message that survives a round trip.
    SEEN["accepted"] += 1
    assert type(message) is model
    model.model_validate(message.model_dump())
    assert codec.decode(codec.encode(message), model).model_dump().keys() == message.model_dump().keys()


@FUZZ
@given(st.binary(max_size=2048), st.sampled_from(MESSAGE_TYPES))
def _fuzz_random_bytes(payload, model):
    _check(payload, model)


@FUZZ
@given(st.sampled_from(range(len(ENCODED))), st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=8), st.integers(0, 3))
def _fuzz_mutated_bytes(index, edits, cut):
    data = bytearray(ENCODED[index])
    for pos, byte in edits:
        data[pos % len(data)] = byte
    if cut:
        data = data[: len(data) * cut // 4]
    _check(bytes(data), type(SAMPLES[index]))


@FUZZ
@given(st.sampled_from(range(len(SAMPLES))), st.data())
def _fuzz_mutated_fields(index, data):
    env = msgpack.unpackb(ENCODED[index], raw=False)
    body = env["m"]
    field = data.draw(st.sampled_from(sorted(body)))
    body[field] = data.draw(trees | st.builds(lambda d, s, b: {"__nd__": d, "s": s, "b": b},
                                               st.sampled_from(["<f8", "<f4", "|u1", "<i8", "|b1", "|O", ">f8", "bogus"]),
                                               st.lists(st.integers(-2, 600), max_size=4), st.binary(max_size=256)))
    _check(msgpack.packb(env, use_bin_type=True), type(SAMPLES[index]))


@FUZZ
@given(st.sampled_from(MESSAGE_TYPES), trees)
def _fuzz_random_structures(model, body):
    _check(msgpack.packb({"t": model.TYPE, "m": body}, use_bin_type=True), model)


def _payloads_checked(fuzz) -> int:
    before = SEEN["payloads"]
    fuzz()
    return SEEN["payloads"] - before


@pytest.mark.parametrize("fuzz", [_fuzz_random_bytes, _fuzz_mutated_bytes, _fuzz_mutated_fields, _fuzz_random_structures],
                         ids=lambda f: f.__name__.removeprefix("_fuzz_"))
def test_fuzzed_payloads_decode_or_raise_decode_error(fuzz):
    """Together 4 x 2,500 = 10,000 payloads, each either a valid message or a DecodeError."""
    assert _payloads_checked(fuzz) >= EXAMPLES
