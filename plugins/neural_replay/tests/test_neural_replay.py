"""Generated recordings, the file format, replay, and the filter's accuracy on decoded neural data."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from tokensteer_intent.filtering import DirectionGate, FilterSettings
from tokensteer_intent.plugin import PluginContext
from tokensteer_plugin_neural_replay import NeuralReplayPlugin
from tokensteer_plugin_neural_replay.generate import GeneratorSettings, generate
from tokensteer_plugin_neural_replay.recording import Recording, load, save
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import DIRECTION_VECTORS, RawIntentSample


@pytest.fixture(scope="module")
def recording() -> Recording:
    return generate(GeneratorSettings(seed=0), n_reaches=12, rest_s_total=70.0)


def nearest(vector) -> str:
    """The named direction closest to a steering vector (itself, under named output)."""
    return max(DIRECTION_VECTORS, key=lambda name: float(np.dot(DIRECTION_VECTORS[name], vector)))


def score(rec: Recording, settings: FilterSettings) -> tuple[float, int, float]:
    """(match fraction over active time, activations that start in rest, rest seconds)."""
    gate = DirectionGate(settings)
    out, false_activations, prev = [], 0, False
    for i in range(len(rec.t)):
        sample = RawIntentSample(stamp=rec.t[i], seq=i, sender="t", source="nr", kind="continuous",
                                 velocity=rec.velocity[i], source_stamp=rec.t[i])
        state = gate.feed(sample, float(rec.t[i]))
        out.append(nearest(state.vector) if state.active else "rest")
        if state.active and not prev and rec.labels[i] == "rest":
            false_activations += 1
        prev = state.active
    out = np.array(out)
    active = rec.labels != "rest"
    return float(np.mean(out[active] == rec.labels[active])), false_activations, float(np.sum(~active) * 0.02)


def test_generated_recording_looks_like_a_decoder(recording):
    rest = recording.labels == "rest"
    speed = np.linalg.norm(recording.velocity, axis=1)
    assert 0.5 < speed[~rest].mean() < 1.2          # reaches decode to roughly the intended speed
    assert 0.03 < speed[rest].mean() < 0.4          # rest is noisy, not zero
    err = recording.velocity - recording.intended
    assert 0.05 < np.sqrt(np.mean(err**2)) < 0.5    # decoder noise
    # lag: the decoded velocity correlates best with the intended one some bins later
    a, b = recording.intended[:, 0], recording.velocity[:, 0]
    lags = [np.corrcoef(a[: len(a) - k], b[k:])[0, 1] for k in range(0, 15)]
    assert int(np.argmax(lags)) >= 1


@pytest.mark.parametrize("output", ["auto", "named"])
def test_filter_tracks_decoded_neural_intent(recording, output):
    """Under either output the steering points the intended way (auto: the vector's nearest name)."""
    match, false_activations, rest_s = score(recording, FilterSettings(output=output))
    print(f"\nmatch over active time {match:.3f}; false activations {false_activations} in {rest_s:.0f} s of rest")
    assert rest_s >= 60.0
    assert match >= 0.90
    assert false_activations == 0


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_file_format_round_trip(tmp_path, recording, suffix):
    path = save(recording, tmp_path / f"rec{suffix}")
    back = load(path)
    np.testing.assert_allclose(back.velocity, recording.velocity, atol=1e-5)
    np.testing.assert_allclose(back.t, recording.t, atol=1e-6)
    assert back.labels.tolist() == recording.labels.tolist()
    assert back.units == "normalized" and back.frame == "base"
    assert back.sample_rate_hz == pytest.approx(50.0)


def test_csv_written_by_hand_drops_in(tmp_path):
    path = tmp_path / "real.csv"
    path.write_text("# sample_rate_hz=50\n# units=m/s\n# frame=screen\nt,vx,vy,label\n0.00,0.1,0.0,right\n0.02,0.2,0.0,right\n")
    rec = load(path)
    assert rec.units == "m/s" and rec.frame == "screen" and rec.velocity.shape == (2, 2)


def test_bad_files_are_named(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, velocity=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="sample_rate_hz"):
        load(bad)
    nan = tmp_path / "nan.npz"
    np.savez(nan, velocity=np.full((3, 2), np.nan), sample_rate_hz=50.0)
    with pytest.raises(ValueError, match="NaN"):
        load(nan)


def _ctx() -> PluginContext:
    return PluginContext("neural_replay", {}, Keys("t"), logging.getLogger("t"))


def test_replay_faster_than_real_time_with_loop(tmp_path, recording):
    short = Recording(recording.t[:50], recording.velocity[:50])
    path = save(short, tmp_path / "short.npz")
    plugin = NeuralReplayPlugin({"path": str(path), "speed": 10, "loop": "true"})
    plugin.start(_ctx())
    t0 = time.monotonic()
    got = []
    for item in plugin.samples():
        got.append(item)
        if len(got) == 120:
            plugin.close()
    elapsed = time.monotonic() - t0
    assert len(got) == 120
    # 120 bins of 20 ms at 10x: ~0.24 s of wall time, recording clock keeps advancing across loops
    assert 0.15 < elapsed < 1.5
    stamps = [s.source_stamp for s in got]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert stamps[-1] - stamps[0] == pytest.approx(119 * 0.02, abs=0.03)


def test_replay_real_time_ends_with_release(tmp_path, recording):
    short = Recording(recording.t[:10], recording.velocity[:10])
    plugin = NeuralReplayPlugin({"path": str(save(short, tmp_path / "s.csv"))})
    plugin.start(_ctx())
    t0 = time.time()
    got = list(plugin.samples())
    assert [g.kind for g in got] == ["continuous"] * 10 + ["release"]
    assert 0.15 < time.time() - t0 < 1.0
    assert abs(got[0].source_stamp - t0) < 0.05  # wall-clock stamps in real time
