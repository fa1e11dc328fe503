"""Filter and gate logic with a fake clock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tokensteer_intent.filtering import DirectionGate, FilterSettings
from tokensteer_intent.pipeline import IntentPipeline, OutputSettings
from tokensteer_proto.messages import RawIntentSample


def raw(kind="continuous", t=0.0, source="src", **f) -> RawIntentSample:
    if "velocity" in f:
        f["velocity"] = np.asarray(f["velocity"], dtype=np.float64)
    return RawIntentSample(stamp=t, seq=1, sender="test", source=source, kind=kind, source_stamp=t, **f)


def feed_const(gate: DirectionGate, v, t0: float, t1: float, dt: float = 0.02, **f):
    states = []
    t = t0
    while t < t1 - 1e-12:
        states.append((t, gate.feed(raw(t=t, velocity=v, **f), t)))
        t += dt
    return states


def test_settings_reject_inverted_hysteresis():
    with pytest.raises(ValueError):
        FilterSettings(on_confidence=0.3, off_confidence=0.4)


def test_dwell_then_activate_then_hold():
    gate = DirectionGate(FilterSettings(dwell_s=0.2))
    states = feed_const(gate, [0.0, 1.0, 0.0], 0.0, 0.5)
    first = next(t for t, s in states if s.active)
    assert 0.2 - 1e-9 <= first <= 0.26
    assert states[-1][1].direction == "left" and states[-1][1].vector == (0.0, 1.0, 0.0)
    assert states[-1][1].magnitude == 0.5


def test_rest_noise_never_activates():
    rng = np.random.default_rng(0)
    gate = DirectionGate(FilterSettings())
    t = 0.0
    for _ in range(3000):  # 60 s at 50 Hz of zero-mean noise
        assert not gate.feed(raw(t=t, velocity=rng.normal(0.0, 0.08, 3)), t).active
        t += 0.02


def test_hysteresis_keeps_a_weakening_direction():
    gate = DirectionGate(FilterSettings(dwell_s=0.0, full_speed=1.0))
    feed_const(gate, [1.0, 0.0, 0.0], 0.0, 0.3)
    assert gate.state.active and gate.state.direction == "forward"
    # between off (0.3) and on (0.5): stays active
    states = feed_const(gate, [0.4, 0.0, 0.0], 0.3, 1.0)
    assert all(s.active for _, s in states)
    states = feed_const(gate, [0.1, 0.0, 0.0], 1.0, 1.6)
    assert not states[-1][1].active and any(s.reason == "low-confidence" for _, s in states)


def test_switch_needs_margin_and_dwell():
    gate = DirectionGate(FilterSettings(dwell_s=0.1, switch_margin=0.2, output="named"))
    feed_const(gate, [1.0, 0.0, 0.0], 0.0, 0.5)
    # a diagonal that barely favours left: no switch (anti-flicker)
    states = feed_const(gate, [0.68, 0.73, 0.0], 0.5, 1.5)
    assert all(s.direction == "forward" for _, s in states)
    states = feed_const(gate, [0.0, 1.0, 0.0], 1.5, 2.0)
    assert states[-1][1].direction == "left"
    assert any(s.reason == "switched" for _, s in states)


def test_discrete_acts_at_once_and_release_and_timeout():
    gate = DirectionGate(FilterSettings(timeout_s=0.5))
    assert gate.feed(raw("discrete", 1.0, direction="up"), 1.0).direction == "up"
    assert gate.feed(raw("discrete", 1.1, direction="down"), 1.1).direction == "down"
    assert not gate.feed(raw("release", 1.2), 1.2).active
    gate.feed(raw("discrete", 2.0, direction="back"), 2.0)
    assert gate.check(2.4).active
    state = gate.check(2.51)
    assert not state.active and state.reason == "timeout"


def test_low_confidence_discrete_is_ignored():
    gate = DirectionGate(FilterSettings())
    assert not gate.feed(raw("discrete", 0.0, direction="up", confidence=0.4), 0.0).active


def test_screen_frame_and_vector_output():
    gate = DirectionGate(FilterSettings(output="vector", dwell_s=0.0))
    states = feed_const(gate, [math.sqrt(0.5), math.sqrt(0.5)], 0.0, 0.3, frame="screen")
    s = states[-1][1]
    assert s.active and s.direction is None
    # screen x right -> base -y; screen y up -> base +x (forward)
    np.testing.assert_allclose(s.vector, [math.sqrt(0.5), -math.sqrt(0.5), 0.0], atol=1e-6)


def test_ms_units_keep_speed():
    gate = DirectionGate(FilterSettings(dwell_s=0.0))
    s = feed_const(gate, [0.0, 0.0, 0.8], 0.0, 0.5, units="m/s")[-1][1]
    assert s.direction == "up" and s.magnitude == pytest.approx(0.8, abs=0.02)


def test_pipeline_rate_release_and_ownership():
    pipe = IntentPipeline(FilterSettings(timeout_s=0.5), OutputSettings(rate_hz=10, idle_rate_hz=1))
    d = pipe.poll(0.0)
    assert d is not None and not d.state.active  # an explicit "no steering" at start
    assert pipe.poll(0.5) is None
    d = pipe.feed(raw("discrete", 1.0, source="kb", direction="left"), 1.0)
    assert d.changed and d.state.direction == "left" and d.source == "kb"
    assert pipe.poll(1.05) is None
    assert pipe.poll(1.11).state.direction == "left"  # a quiet owner is re-sent every period
    # a streaming owner: the re-send waits for the next sample and rides on it
    assert pipe.feed(raw("discrete", 1.15, source="kb", direction="left"), 1.15) is None
    assert pipe.feed(raw("discrete", 1.19, source="kb", direction="left"), 1.19) is None
    assert pipe.poll(1.215) is None  # a period since the send, but a sample came 25 ms ago
    assert pipe.feed(raw("discrete", 1.23, source="kb", direction="left"), 1.23).state.direction == "left"
    # another source cannot take over while kb is active
    assert pipe.feed(raw("discrete", 1.28, source="bci", direction="up"), 1.28) is None
    d = pipe.feed(raw("release", 1.3, source="kb"), 1.3)
    assert d.changed and d.source == "bci" and d.state.direction == "up"
    d = pipe.poll(1.79)  # bci timed out (last at 1.28)
    assert d.changed and not d.state.active
    assert pipe.poll(2.0) is None
    assert pipe.poll(2.8) is not None  # idle re-send at 1 Hz


def test_any_valid_stream_gives_valid_direction_messages():
    """Property: whatever valid samples arrive, every decision is a valid DirectionIntent."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from tokensteer_proto.messages import DIRECTION_VECTORS, DirectionIntent

    finite = st.floats(-3.0, 3.0, allow_nan=False)
    sample = st.one_of(
        st.tuples(st.just("continuous"), st.lists(finite, min_size=2, max_size=3), st.sampled_from(["base", "screen"]),
                  st.sampled_from(["normalized", "m/s"])),
        st.tuples(st.just("discrete"), st.sampled_from(sorted(DIRECTION_VECTORS)), st.floats(0.0, 1.0)),
        st.tuples(st.just("release")),
    )
    stream = st.lists(st.tuples(sample, st.floats(0.0, 0.7), st.sampled_from(["a", "b"])), max_size=60)

    @settings(max_examples=60, deadline=None)
    @given(stream, st.sampled_from(["auto", "named", "vector"]))
    def run(items, output):
        pipe = IntentPipeline(FilterSettings(output=output))
        t = 0.0
        for spec, dt, source in items:
            t += dt
            fields = {}
            if spec[0] == "continuous":
                fields = {"velocity": spec[1], "frame": spec[2], "units": spec[3]}
            elif spec[0] == "discrete":
                fields = {"direction": spec[1], "confidence": spec[2]}
            for step in (lambda: pipe.feed(raw(spec[0], t, source=source, **fields), t), lambda: pipe.poll(t + dt / 2)):
                d = step()
                if d is None:
                    continue
                s = d.state
                DirectionIntent(stamp=t, seq=1, sender="t", active=s.active, source=d.source, direction=s.direction,
                                vector=None if s.vector is None else np.asarray(s.vector), magnitude=s.magnitude,
                                confidence=s.confidence)
                assert not s.active or pipe.gates[d.source].state.active

    run()


def _heading(deg: float, speed: float = 1.0) -> list[float]:
    return [speed * math.cos(math.radians(deg)), speed * math.sin(math.radians(deg)), 0.0]


def test_auto_output_keeps_a_continuous_vector_and_its_speed_and_names_discrete_input():
    gate = DirectionGate(FilterSettings(dwell_s=0.0, magnitude=0.5))
    s = feed_const(gate, _heading(30.0, 0.8), 0.0, 0.5)[-1][1]
    assert s.active and s.direction is None
    np.testing.assert_allclose(s.vector, _heading(30.0), atol=1e-3)
    assert s.magnitude == pytest.approx(0.8 * 0.5, rel=0.02)  # normalized 0.8 of full speed at 0.5 m/s
    d = gate.feed(raw("discrete", 0.6, direction="left"), 0.6)
    assert d.direction == "left" and d.vector == (0.0, 1.0, 0.0) and d.magnitude == 0.5
    named = DirectionGate(FilterSettings(dwell_s=0.0, output="named"))
    s = feed_const(named, _heading(30.0, 0.8), 0.0, 0.5)[-1][1]
    assert s.direction == "forward" and s.vector == (1.0, 0.0, 0.0) and s.magnitude == 0.5


def test_vector_dwell_needs_a_steady_heading_not_a_steady_name():
    # a noisy diagonal: the nearest name flips every sample, the heading stays within the cone
    gate = DirectionGate(FilterSettings(dwell_s=0.2, dwell_cone_deg=30.0, measurement_noise=0.001))
    states, t = [], 0.0
    for i in range(30):
        states.append((t, gate.feed(raw(t=t, velocity=_heading(45.0 + (8.0 if i % 2 else -8.0))), t)))
        t += 0.02
    first = next(t for t, s in states if s.active)
    assert 0.2 - 1e-9 <= first <= 0.26
    named = DirectionGate(FilterSettings(dwell_s=0.2, output="named", measurement_noise=0.001))
    t = 0.0
    for i in range(30):
        assert not named.feed(raw(t=t, velocity=_heading(45.0 + (8.0 if i % 2 else -8.0))), t).active
        t += 0.02
    # a heading that swings wider than the cone keeps restarting the dwell: never active
    swing = DirectionGate(FilterSettings(dwell_s=0.2, dwell_cone_deg=30.0, measurement_noise=0.001))
    t = 0.0
    for i in range(30):
        assert not swing.feed(raw(t=t, velocity=_heading(0.0 if (i // 4) % 2 else 70.0)), t).active
        t += 0.02


def test_vector_hysteresis_and_reversal_through_rest():
    gate = DirectionGate(FilterSettings(dwell_s=0.1, full_speed=1.0))
    feed_const(gate, _heading(30.0), 0.0, 0.4)
    assert gate.state.active
    assert all(s.active for _, s in feed_const(gate, _heading(30.0, 0.4), 0.4, 1.0))  # between off and on
    np.testing.assert_allclose(gate.state.vector, _heading(30.0), atol=1e-6)
    # a reversal: the held heading is kept (or released at low speed) until the new one has dwelt
    states = feed_const(gate, _heading(210.0), 1.0, 1.6)
    cone = math.cos(math.radians(30.0))
    for t, s in states:
        if not s.active:
            continue
        old, new = np.dot(s.vector, _heading(30.0)), np.dot(s.vector, _heading(210.0))
        assert old >= 1 - 1e-9 or (new >= cone and t - 1.0 >= 0.1 - 1e-9), (t, s)
    assert "switched" in [s.reason for _, s in states] or "low-confidence" in [s.reason for _, s in states]
    np.testing.assert_allclose(states[-1][1].vector, _heading(210.0), atol=1e-2)


def test_a_fast_vector_stream_is_sent_on_real_turns_and_at_the_steady_rate():
    pipe = IntentPipeline(FilterSettings(dwell_s=0.0, measurement_noise=0.001),
                          OutputSettings(rate_hz=20, vector_step_deg=5.0))
    sent, t = [], 0.0
    for i in range(2000):  # 2 s at 1 kHz, turning 200 degrees a second
        d = pipe.feed(raw(t=t, velocity=_heading(200.0 * t), source="lsl"), t)
        if d is not None and d.state.active:
            sent.append((t, d))
        t += 0.001
    # a message on every 5-degree turn (every 25 ms), never one per sample
    assert 60 <= len(sent) <= 100, len(sent)
    assert sum(d.changed for _, d in sent) >= 60
    angles = np.degrees(np.unwrap([math.atan2(d.state.vector[1], d.state.vector[0]) for _, d in sent]))
    assert np.max(np.diff(angles)) <= 5.0 + 0.5  # no message lags more than a step (plus a sample's turn)
    # a steady heading: only the steady rate
    steady, t = 0, 2.0
    for i in range(1000):
        steady += pipe.feed(raw(t=t, velocity=_heading(45.0), source="lsl"), t) is not None
        t += 0.001
    assert 18 <= steady <= 24


def test_a_named_press_takes_over_from_a_vector_of_the_same_source():
    gate = DirectionGate(FilterSettings(dwell_s=0.0))
    feed_const(gate, _heading(30.0), 0.0, 0.3)
    assert gate.state.active and gate.state.direction is None
    s = gate.feed(raw("discrete", 0.4, direction="up"), 0.4)
    assert s.active and s.direction == "up" and s.reason == "switched"
