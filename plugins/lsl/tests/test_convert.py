"""Channel mapping, timestamps and the sample checks, without LSL (pure logic, a fake clock)."""

from __future__ import annotations

import numpy as np
import pytest

from tokensteer_intent.plugin import IntentInput
from tokensteer_plugin_lsl.channels import ChannelMap, StreamFormatError
from tokensteer_plugin_lsl.convert import ChunkConverter
from tokensteer_plugin_lsl.loopback import session_of, write_config
from tokensteer_plugin_lsl.settings import LslSettings
from tokensteer_plugin_lsl.timing import StampMapper

LABELS = ["vx", "vy", "vz", "go", "p", "n"]


class Clock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def converter(options: dict, labels=LABELS, wall: Clock | None = None, **mapper) -> ChunkConverter:
    s = LslSettings.from_options({"name": "v", **options})
    wall = wall or Clock()
    lsl = Clock(50.0)  # the LSL clock runs 950 s behind the wall clock here
    stamps = StampMapper(s.max_future_s, s.max_age_s, lsl, wall, **mapper)
    return ChunkConverter(s, s.channels.resolve(len(labels), "float32", labels), stamps)


def run(conv: ChunkConverter, rows, ts) -> list:
    return list(conv.convert(np.asarray(rows, dtype=float), np.asarray(ts, dtype=float)))


def test_channels_by_index_label_and_sign():
    m = ChannelMap.from_options({"x": "vy", "y": "-0", "z": 2}).resolve(3, "double64", ["vx", "vy", "vz"])
    v = m.velocity(np.array([[1.0, 2.0, 3.0]]))
    np.testing.assert_allclose(v, [[2.0, -1.0, 3.0]])


@pytest.mark.parametrize("options,count,fmt,labels,match", [
    ({}, 1, "float32", [None], "channel 1, but the stream has 1 channels"),
    ({"z": 2}, 2, "float32", [None, None], "z is channel 2"),
    ({"channel_count": 3}, 4, "float32", [None] * 4, "has 4 channels, the settings say 3"),
    ({}, 3, "string", [None] * 3, "not numeric"),
    ({"x": "cursor_x"}, 3, "float32", ["vx", "vy", None], "labelled 'cursor_x'; the stream's labels: vx, vy"),
    ({"x": 1}, 3, "float32", [None] * 3, "channel 1 is both x and y"),
])
def test_a_stream_that_is_not_the_velocity_asked_for_is_a_typed_error(options, count, fmt, labels, match):
    with pytest.raises(StreamFormatError, match=match):
        ChannelMap.from_options(options).resolve(count, fmt, labels)


@pytest.mark.parametrize("options", [{"frame": "cursor"}, {"units": "mm"}, {"scale": "0"}, {"x": "-"},
                                     {"gate": "-3"}, {"max_age_s": "-1"}, {"channel_count": 1}, {"name": "a'b"}])
def test_bad_options_are_refused_when_built(options):
    with pytest.raises(ValueError):
        LslSettings.from_options(options)


def test_good_samples_carry_wall_clock_stamps_and_the_mapping():
    conv = converter({"x": "vx", "y": "vy", "z": "vz", "scale": 2.0, "frame": "screen", "units": "m/s", "max_rate_hz": 0})
    out = run(conv, [[0.1, 0.2, 0.0, 1, 1, 0], [0.3, 0.0, 0.1, 1, 1, 1]], [49.98, 49.99])
    assert [type(o) for o in out] == [IntentInput, IntentInput]
    np.testing.assert_allclose(out[1].velocity, [0.6, 0.0, 0.2])
    assert out[0].source_stamp == pytest.approx(999.98) and out[1].source_stamp == pytest.approx(999.99)
    assert out[0].frame == "screen" and out[0].units == "m/s" and out[0].kind == "continuous"


def test_time_correction_moves_the_stamps():
    conv = converter({}, correction=0.25)  # the outlet's clock is 0.25 s behind this machine's LSL clock
    (sample,) = run(conv, [[1, 0, 0, 1, 1, 0]], [49.7])
    assert sample.source_stamp == pytest.approx(999.95)


@pytest.mark.parametrize("bad_row,bad_ts,reason", [
    ([np.nan, 0, 0, 1, 1, 1], 49.99, "non-finite velocity"),
    ([np.inf, 0, 0, 1, 1, 1], 49.99, "non-finite velocity"),
    ([1, 0, 0, 1, 1.5, 1], 49.99, "confidence outside [0, 1]"),
    ([1, 0, 0, 1, np.nan, 1], 49.99, "confidence outside [0, 1]"),
    ([1, 0, 0, 1, 1, 1], 50.0 + 3600.0, "timestamp future"),
    ([1, 0, 0, 1, 1, 1], 49.0, "timestamp stale"),
    ([1, 0, 0, 1, 1, 1], 49.90, "timestamp backwards"),
])
def test_an_unsound_sample_never_steers_and_stops_the_steering_at_once(bad_row, bad_ts, reason):
    conv = converter({"confidence": "p"})
    good = run(conv, [[1, 0, 0, 1, 1, 0]], [49.95])
    assert len(good) == 1 and conv.steering
    out = run(conv, [bad_row, bad_row], [bad_ts, bad_ts])
    assert out[0] == ("refused", reason)
    assert [o.kind for o in out if isinstance(o, IntentInput)] == ["release"]  # once, not per sample
    assert out[1].source_stamp >= good[0].source_stamp
    assert conv.counts[reason] == 2 and not conv.steering
    # sound again: steers again, with stamps after the release
    after = run(conv, [[0, 1, 0, 1, 0.9, 2]], [49.999])
    assert after[0].kind == "continuous" and after[0].confidence == pytest.approx(0.9)
    assert after[0].source_stamp >= out[1].source_stamp


def test_the_gate_channel_releases_and_holds():
    conv = converter({"gate": "go"})
    out = run(conv, [[1, 0, 0, 1, 1, 0], [1, 0, 0, 0, 1, 0], [1, 0, 0, 0.2, 1, 0], [0, 1, 0, 0.9, 1, 0]],
              [49.95, 49.96, 49.97, 49.98])
    assert [o.kind for o in out] == ["continuous", "release", "continuous"]
    assert conv.counts["gate closed"] == 2


def test_counter_gaps_are_counted_as_lost():
    conv = converter({"counter": "n"})
    run(conv, [[1, 0, 0, 1, 1, 0], [1, 0, 0, 1, 1, 1], [1, 0, 0, 1, 1, 4]], [49.95, 49.96, 49.97])
    run(conv, [[1, 0, 0, 1, 1, 5], [1, 0, 0, 1, 1, 9]], [49.98, 49.99])
    assert conv.counts["lost"] == 2 + 3 and conv.counts["received"] == 5


def test_loopback_config_names_its_session(tmp_path):
    path = write_config("run-42", tmp_path / "lsl.cfg")
    text = path.read_text()
    assert session_of(path) == "run-42"
    for line in ("ResolveScope = machine", "KnownPeers = {127.0.0.1}", "IPv6 = disable", "ListenAddress = 127.0.0.1"):
        assert line in text
    with pytest.raises(ValueError):
        write_config("a\n[lab]", tmp_path / "x.cfg")


def test_a_stale_backlog_before_fresh_samples_is_dropped_without_stopping_the_steering():
    conv = converter({})
    run(conv, [[1, 0, 0, 1, 1, 0]], [49.95])
    out = run(conv, [[1, 0, 0, 1, 1, 0]] * 3, [49.0, 49.1, 49.97])  # a backlog after a stall, then now
    assert out[0] == ("refused", "timestamp stale")
    assert [o.kind for o in out[1:]] == ["continuous"] and conv.steering


def test_whatever_the_stream_does_the_stamps_yielded_never_go_back():
    """Property: sound, unsound, stale and future samples in any chunking give stamps that the
    intent service accepts (never before the previous one), releases included."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    row = st.sampled_from([[1, 0, 0, 1, 1, 0], [np.nan, 0, 0, 1, 1, 0], [1, 0, 0, 0, 1, 0], [1, 0, 0, 1, 2, 0]])
    ts = st.floats(48.0, 50.5)
    chunks = st.lists(st.lists(st.tuples(row, ts), min_size=1, max_size=6), max_size=8)

    @settings(max_examples=80, deadline=None)
    @given(chunks, st.lists(st.booleans(), max_size=8))
    def check(items, stalls):
        conv = converter({"gate": "go", "confidence": "p"})
        last = float("-inf")
        for k, chunk in enumerate(items):
            rows, stamps = [r for r, _ in chunk], sorted(t for _, t in chunk)
            out = [o for o in run(conv, rows, stamps) if not isinstance(o, tuple)]
            if k < len(stalls) and stalls[k]:
                out += [o for o in conv.release("stream stalled") if not isinstance(o, tuple)]
            for o in out:
                assert o.source_stamp >= last
                last = o.source_stamp

    check()


@pytest.mark.parametrize("rate,expected", [(100.0, (100, 102)), (50.0, (50, 52)), (0.0, (1000, 1000))])
def test_a_fast_stream_is_sent_on_at_max_rate_as_means_of_what_arrived(rate, expected):
    conv = converter({"max_rate_hz": rate, "confidence": "p", "max_age_s": 5})
    ts = 49.0 + np.arange(1000) * 0.001  # 1 s at 1 kHz, pulled in chunks of 7 (chunks do not split the periods)
    rows = np.array([[np.sin(k / 50.0), 0, 0, 1, 0.5, 0] for k in range(1000)])
    out = []
    for a in range(0, 1000, 7):
        out += run(conv, rows[a:a + 7], ts[a:a + 7])
    assert all(o.kind == "continuous" for o in out)
    assert expected[0] <= len(out) <= expected[1] and conv.counts["accepted"] == 1000
    assert out[0].source_stamp == pytest.approx(ts[0] + 950.0)  # the first sample goes at once
    gaps = np.diff([o.source_stamp for o in out])
    if rate:
        assert gaps.min() >= 1.0 / rate - 1e-9 and gaps.max() <= 1.0 / rate + 0.001 + 1e-9
        # each send is the mean of the samples since the previous one
        second = rows[1:int(round(1000 / rate)) + 1, 0].mean()
        assert out[1].velocity[0] == pytest.approx(second)


def test_a_child_that_isolates_joins_its_parents_session():
    import os
    import subprocess
    import sys

    from tokensteer_plugin_lsl import loopback

    parent = loopback.isolate()
    code = "from tokensteer_plugin_lsl import loopback; print(loopback.isolate())"
    child = subprocess.run([sys.executable, "-c", code], env=dict(os.environ), capture_output=True, text=True, timeout=60)
    assert child.stdout.strip() == str(parent)
