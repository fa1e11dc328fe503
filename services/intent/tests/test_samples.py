"""Validation of plugin output into RawIntentSample: every bad input is a typed IntentError."""

from __future__ import annotations

import itertools

import pytest

from tokensteer_intent.plugin import IntentInput
from tokensteer_intent.samples import SampleValidator
from tokensteer_proto.errors import IntentError
from tokensteer_proto.messages import RawIntentSample

_seq = itertools.count(1)


def make(**f) -> RawIntentSample:
    return RawIntentSample.now("test", next(_seq), **f)


def test_valid_inputs_pass():
    v = SampleValidator()
    assert v.check(IntentInput.discrete("left", 0.9, stamp=1.0), "kb", make).direction == "left"
    raw = v.check(IntentInput.continuous([0.1, 0.2], stamp=2.0, frame="screen"), "kb", make)
    assert raw.velocity.tolist() == [0.1, 0.2] and raw.frame == "screen"
    assert v.check(IntentInput.release(stamp=2.0), "kb", make).kind == "release"  # equal stamps are fine
    assert v.check(raw, "kb", make).source == "kb"  # a ready RawIntentSample passes too


@pytest.mark.parametrize(
    "item, match",
    [
        (IntentInput.continuous([float("nan"), 0.0], stamp=1.0), "not finite"),
        (IntentInput.continuous([float("inf"), 0.0, 0.0], stamp=1.0), "not finite"),
        (IntentInput.continuous([1.0], stamp=1.0), "2-D or 3-D"),
        (IntentInput.continuous(["a", "b"], stamp=1.0), "not numeric"),
        (IntentInput.discrete("north", stamp=1.0), "unknown direction 'north'; valid: forward"),
        (IntentInput.discrete("up", confidence=1.5, stamp=1.0), "confidence"),
        (IntentInput("wiggle", 1.0), "unknown kind"),
        (IntentInput("release", float("nan")), "source_stamp"),
        (IntentInput("discrete", 1.0, direction="up", frame="moon"), "unknown frame"),
        (IntentInput("release", 1.0, direction="up"), "carries no direction"),
        ({"kind": "discrete"}, "not an IntentInput"),
    ],
)
def test_bad_inputs_are_typed_rejections(item, match):
    with pytest.raises(IntentError, match=match):
        SampleValidator().check(item, "src", make)


def test_out_of_order_stamps_are_rejected_per_source():
    v = SampleValidator()
    v.check(IntentInput.discrete("up", stamp=5.0), "a", make)
    with pytest.raises(IntentError, match="out-of-order"):
        v.check(IntentInput.discrete("up", stamp=4.9), "a", make)
    v.check(IntentInput.discrete("up", stamp=1.0), "b", make)  # another source has its own clock
    v.check(IntentInput.discrete("up", stamp=5.1), "a", make)  # a rejection does not poison the source


def test_spoofed_source_is_rejected():
    raw = make(source="other", kind="release", source_stamp=1.0)
    with pytest.raises(IntentError, match="claims source"):
        SampleValidator().check(raw, "kb", make)
