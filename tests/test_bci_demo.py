"""The decoder in the loop: synthetic neural LSL outlet -> Kalman decoder fitted on its calibration
block -> LSL velocity stream -> the lsl plugin -> steering tokens in a running deployment.

Each program is its own process (`tokensteer bci-neural`, `bci-decoder`, and the services); LSL
stays on loopback in this run's own session. The decoded vector has a real decoder's error, so
the test asks for the steering to point roughly the intended way, along a vector (not snapped to
a named direction), at a speed the decoder chose.
"""

from __future__ import annotations

import pytest

pytest.importorskip("tokensteer_plugin_lsl")
from tokensteer_plugin_lsl import loopback  # noqa: E402

loopback.isolate()

from tokensteer.bci.demo import BciDemoOptions, run_bci_demo  # noqa: E402
from tokensteer.bci.streams import Reach, heading  # noqa: E402
from tokensteer.client import PolicySetup  # noqa: E402


def test_reach_markers_round_trip_and_bad_ones_are_refused():
    r = Reach.parse(Reach(heading(30.0), 1.5).marker())
    assert abs(float(r.direction @ heading(30.0)) - 1.0) < 1e-9 and r.seconds == 1.5
    for bad in ("reach 0 0 0 1", "reach 1 0 0 -1", "reach nan 0 0 1", "go left", "reach 1 0 0 999"):
        with pytest.raises(ValueError):
            Reach.parse(bad)


@pytest.mark.e2e  # starts the services and LSL processes (the quick tier skips it)
@pytest.mark.timeout(900)
def test_a_decoded_neural_stream_steers_along_the_users_heading(tmp_path):
    options = BciDemoOptions(heading_deg=30.0, reach_s=2.0, max_steps=75, out_dir=tmp_path, spawn=True, rate_hz=250.0,
                             calibration_s=20.0, policy=PolicySetup(tiny=True))
    summary = run_bci_demo(options, report=lambda line: None)
    (episode,) = summary["episodes"]
    assert (tmp_path / "summary.json").is_file()
    assert episode["steering_messages"] > 0, "the decoded reach never reached the kinematics service"
    assert episode["named_directions_in_tokens"] == [], "a continuous source was snapped to a named direction"
    assert episode["steering_error_deg"] < 35.0, episode
    assert 0.1 < episode["mean_speed_m_s"] <= 1.0
