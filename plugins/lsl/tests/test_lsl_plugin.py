"""The plugin against real LSL outlets in other processes (loopback only, this run's own session)."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from tokensteer_intent.errors import PluginError
from tokensteer_plugin_lsl import LslPlugin, loopback
from tokensteer_plugin_lsl.loopback import session_of
from tokensteer_proto.messages import RawIntentSample
from tokensteer_intent.samples import SampleValidator
from tokensteer_intent.plugin import PluginContext
from tokensteer_proto.keys import Keys

from tokensteer_plugin_lsl.testing import Outlet, Running


def unique(prefix: str) -> str:
    return f"{prefix}-{time.monotonic_ns()}"


def test_the_run_is_on_a_loopback_session_of_its_own():
    import os

    path = os.environ[loopback.ENV]
    assert session_of(path).startswith("test-") and "ResolveScope = machine" in open(path).read()


def test_a_velocity_stream_becomes_valid_continuous_samples_with_fresh_stamps():
    name = unique("vel")
    with Outlet("--name", name, "--vector", "0.5,-0.25,0.1", "--rate", "200", "--seconds", "30"), \
            Running({"name": name, "x": "vx", "y": "-vy", "z": "vz", "units": "m/s"}) as run:
        run.wait_for(lambda: len(run.items) >= 50)
        items = list(run.items)
    validator, seq = SampleValidator(), iter(range(1, 10**6))
    checked = [validator.check(i, "lsl", lambda **f: RawIntentSample.now("t", next(seq), **f)) for i in items]
    assert all(c.kind == "continuous" and c.units == "m/s" for c in checked)
    np.testing.assert_allclose(checked[-1].velocity, [0.5, 0.25, 0.1], rtol=1e-6)
    stamps = np.array([c.source_stamp for c in checked])
    assert np.all(np.diff(stamps) >= 0)
    assert abs(stamps[-1] - time.time()) < 5.0  # on the wall clock (not LSL's), near now


@pytest.mark.parametrize("args,options,match", [
    (["--vector", "1,0"], {"z": 2}, "z is channel 2, but the stream has 2 channels"),
    (["--vector", "1,0,0"], {"channel_count": 2}, "has 3 channels, the settings say 2"),
    (["--vector", "1,0,0", "--format", "string"], {}, "not numeric"),
    (["--vector", "1,0,0"], {"x": "cursor_x"}, "labelled 'cursor_x'"),
])
def test_a_stream_of_the_wrong_shape_is_refused_at_start(args, options, match):
    name = unique("bad")
    plugin = LslPlugin({"name": name, "resolve_timeout_s": 10, **options})
    ctx = PluginContext("lsl", {}, Keys("t"), __import__("logging").getLogger("t"))
    with Outlet("--name", name, "--rate", "100", "--seconds", "30", *args):
        with pytest.raises(PluginError, match=match):
            plugin.start(ctx)
    plugin.close()


def test_no_stream_or_no_selector_is_refused_at_start():
    ctx = PluginContext("lsl", {}, Keys("t"), __import__("logging").getLogger("t"))
    with pytest.raises(PluginError, match="set name, type or source_id"):
        LslPlugin({}).start(ctx)
    with pytest.raises(PluginError, match="no LSL stream name='nobody"):
        LslPlugin({"name": unique("nobody"), "resolve_timeout_s": 0.5}).start(ctx)


def test_another_session_does_not_see_our_streams(tmp_path):
    import os
    import subprocess
    import sys

    name = unique("private")
    other = loopback.write_config(loopback.unique_session("other"), tmp_path / "other.cfg")
    code = f"import pylsl; print(len(pylsl.resolve_bypred(\"name='{name}'\", 1, 2.0)))"
    with Outlet("--name", name, "--rate", "50", "--seconds", "30"):
        seen = {}
        for label, cfg in (("ours", os.environ[loopback.ENV]), ("other", str(other))):
            out = subprocess.run([sys.executable, "-c", code], env={**os.environ, loopback.ENV: cfg},
                                 capture_output=True, text=True, timeout=60)
            seen[label] = int(out.stdout.strip())
    assert seen == {"ours": 1, "other": 0}


def test_a_stream_that_vanishes_releases_and_comes_back():
    name = unique("vanish")
    options = {"name": name, "retry_s": 0.2}
    with Outlet("--name", name, "--vector", "1,0,0", "--rate", "100", "--seconds", "60") as out, Running(options) as run:
        run.wait_for(lambda: len(run.items) >= 20)
        out.kill()
        run.wait_for(lambda: "release" in run.kinds())
        before = len(run.items)
        assert any("stream lost" in m or "stalled" in m for m in run.records.messages())
        time.sleep(0.5)
        assert len(run.items) == before  # nothing steers while the stream is gone
        with Outlet("--name", name, "--vector", "0,1,0", "--rate", "100", "--seconds", "60"):
            run.wait_for(lambda: len(run.items) >= before + 20)
        back = [i for i in run.items[before:] if i.kind == "continuous"]
        np.testing.assert_allclose(back[-1].velocity, [0.0, 1.0], atol=1e-6)  # x, y: no z channel set
        assert any("stream open" in m for m in run.records.messages()[1:])


def test_a_frozen_outlet_is_a_stall_and_releases():
    name = unique("stall")
    with Outlet("--name", name, "--rate", "100", "--seconds", "60") as out, Running({"name": name, "stall_s": 0.2}) as run:
        run.wait_for(lambda: len(run.items) >= 20)
        out.signal(signal.SIGSTOP)
        run.wait_for(lambda: "release" in run.kinds())
        assert any("stalled" in m for m in run.records.messages())
        n = len(run.items)
        out.signal(signal.SIGCONT)
        run.wait_for(lambda: len(run.items) > n + 5)
        assert any("resumed" in m for m in run.records.messages())


@pytest.mark.parametrize("args,reason", [(["--nan-after", "0.5"], "non-finite velocity"),
                                         (["--future", "3600"], "timestamp future")])
def test_nan_samples_and_far_future_timestamps_never_steer(args, reason):
    name = unique("faulty")
    with Outlet("--name", name, "--rate", "100", "--seconds", "60", *args), Running({"name": name}) as run:
        run.wait_for(lambda: any(f"refused: {reason}" in m for m in run.records.messages()))
        time.sleep(0.3)
        conv = run.plugin._converter
        assert conv is not None and conv.counts[reason] > 0
        kinds = run.kinds()
        # whatever steered before the fault, a release follows it and nothing steers after
        if "continuous" in kinds:
            assert kinds[-1] == "release"
        n = len(run.items)
        time.sleep(0.3)
        assert len(run.items) == n
