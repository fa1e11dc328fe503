"""Codec round trips for every message, and rejection of malformed payloads."""

import msgpack
import numpy as np
import pytest

from tokensteer_proto import codec
from tokensteer_proto.errors import DecodeError
from tokensteer_proto.messages import MESSAGE_TYPES, DecodeTrace, DirectionIntent, Observation, PolicySpec, SteeringTokens
from tokensteer_proto.testing import sample_messages

SAMPLES = sample_messages()


def _equal(a, b) -> bool:
    da, db = a.model_dump(), b.model_dump()
    return da.keys() == db.keys() and all(_same(da[k], db[k]) for k in da)


def _same(x, y) -> bool:
    if isinstance(x, np.ndarray):
        return isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
    if isinstance(x, dict):
        return isinstance(y, dict) and x.keys() == y.keys() and all(_same(x[k], y[k]) for k in x)
    return x == y


def test_every_message_type_has_a_sample():
    assert {type(m) for m in SAMPLES} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: f"{m.TYPE}-{m.seq}")
def test_round_trip(message):
    decoded = codec.decode(codec.encode(message), type(message))
    assert type(decoded) is type(message)
    assert _equal(decoded, message)


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: f"{m.TYPE}-{m.seq}")
def test_wrong_type_is_rejected(message):
    other = next(t for t in MESSAGE_TYPES if t is not type(message))
    with pytest.raises(DecodeError, match=f"expected {other.TYPE}"):
        codec.decode(codec.encode(message), other)


def _envelope(message) -> dict:
    return msgpack.unpackb(codec.encode(message), raw=False)


def _repack(env) -> bytes:
    return msgpack.packb(env, use_bin_type=True)


def test_unknown_field_is_rejected():
    env = _envelope(SAMPLES[3])
    env["m"]["surprise"] = 1
    with pytest.raises(DecodeError):
        codec.decode(_repack(env), DirectionIntent)


@pytest.mark.parametrize("dtype", ["|O", "<U4", ">f8", "<c16", "<f2", "|V8"])
def test_disallowed_dtype_is_rejected(dtype):
    env = _envelope(SAMPLES[3 - 1])
    env["m"]["vector"] = {"__nd__": dtype, "s": [3], "b": b"\0" * 24}
    with pytest.raises(DecodeError):
        codec.decode(_repack(env), DirectionIntent)


def test_array_byte_count_must_match_shape():
    env = _envelope(SAMPLES[2])
    env["m"]["vector"]["b"] = env["m"]["vector"]["b"][:-8]
    with pytest.raises(DecodeError, match="needs 24 bytes"):
        codec.decode(_repack(env), DirectionIntent)


def test_nan_in_array_is_rejected():
    env = _envelope(SAMPLES[2])
    env["m"]["vector"]["b"] = np.array([np.nan, 0, 1.0]).tobytes()
    with pytest.raises(DecodeError):
        codec.decode(_repack(env), DirectionIntent)


def test_an_undefined_entropy_crosses_the_wire_as_nan_and_infinity_never():
    """DecodeTrace's entropies may be NaN ("undefined": no probability in the action range), so a
    report can leave them out instead of reading 0, i.e. certainty; infinity is still refused."""
    trace = next(m for m in SAMPLES if isinstance(m, DecodeTrace))
    n = len(trace.ids)
    undefined = trace.model_copy(update={"entropy_action": np.r_[np.nan, np.ones(n - 1)]})
    back = codec.decode(codec.encode(undefined), DecodeTrace)
    assert np.isnan(back.entropy_action[0]) and np.array_equal(back.entropy_action[1:], np.ones(n - 1))
    env = _envelope(trace)
    env["m"]["entropy_full"]["b"] = np.r_[np.inf, np.ones(n - 1)].tobytes()
    with pytest.raises(DecodeError, match="infinity"):
        codec.decode(_repack(env), DecodeTrace)


def test_nan_scalar_is_rejected():
    env = _envelope(SAMPLES[2])
    env["m"]["magnitude"] = float("nan")
    with pytest.raises(DecodeError):
        codec.decode(_repack(env), DirectionIntent)


def test_oversized_image_is_rejected():
    obs = SAMPLES[6]
    env = _envelope(obs)
    big = np.zeros((600, 10, 3), np.uint8)
    env["m"]["wrist_image"] = {"__nd__": "|u1", "s": [600, 10, 3], "b": big.tobytes()}
    with pytest.raises(DecodeError):
        codec.decode(_repack(env), Observation)


def test_payload_over_the_limit_is_rejected_both_ways():
    with pytest.raises(DecodeError, match="limit"):
        codec.decode(b"\x00" * (codec.MAX_MESSAGE_BYTES + 1), Observation)
    huge = SAMPLES[6].model_copy(update={"instruction": "x"})
    object.__setattr__(huge, "exterior_image", np.zeros((5000, 500, 3), np.uint8))  # bypass validation
    with pytest.raises(ValueError, match="limit"):
        codec.encode(huge)


def test_ext_types_are_rejected():
    payload = msgpack.packb({"t": "DirectionIntent", "m": msgpack.ExtType(1, b"x")})
    with pytest.raises(DecodeError):
        codec.decode(payload, DirectionIntent)


@pytest.mark.parametrize("type_name", [["EpisodeEvent"], {"a": 1}, 7, None])
def test_envelope_type_that_is_not_a_string_is_rejected(type_name):
    """Found by the fuzz test: a list as the type name raised TypeError (unhashable), not DecodeError."""
    with pytest.raises(DecodeError, match="envelope"):
        codec.decode(msgpack.packb({"t": type_name, "m": {}}), DirectionIntent)


def test_inconsistent_steering_tokens_are_rejected():
    env = _envelope(SAMPLES[4])
    env["m"]["horizon"] = 9
    with pytest.raises(DecodeError):
        codec.decode(_repack(env), SteeringTokens)


@pytest.mark.parametrize("field, value", [("execute_steps", 11), ("execute_steps", 0), ("image_size", [64]),
                                          ("image_size", [4, 64]), ("image_size", [64, 4096])])
def test_inconsistent_policy_spec_is_rejected(field, value):
    spec = next(m for m in SAMPLES if isinstance(m, PolicySpec))
    env = _envelope(spec)
    env["m"][field] = value
    with pytest.raises(DecodeError):
        codec.decode(_repack(env), PolicySpec)


def test_arrays_are_read_only():
    decoded = codec.decode(codec.encode(SAMPLES[4]), SteeringTokens)
    with pytest.raises(ValueError):
        decoded.ids[0] = 1
