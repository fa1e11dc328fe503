"""`tokensteer view` over real processes: a short steered episode is saved as an .rrd file, read
back with rerun's own reader, and holds the camera images, the tool path, the intent arrow and
the token stream."""

from __future__ import annotations

import collections
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh
from tokensteer_proto import codec
from tokensteer_proto.messages import EpisodeCommand, EpisodeEvent

from tokensteer.demo import DemoOptions, demo_definitions
from tokensteer.launcher import Launcher, client_settings
from tokensteer_proto.testing import unique_namespace


def read_rrd(path: Path) -> dict[str, list]:
    """Entity path -> its chunks' record batches (rerun's own reader)."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = collections.defaultdict(list)
    for chunk in RrdReader(path).stream():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return out


def column(batches: list, suffix: str) -> list:
    """Every non-null row of the column whose name ends with `suffix`, across chunks; a row is the
    list of the component's instances logged at that time."""
    rows = []
    for rb in batches:
        name = next((n for n in rb.schema.names if n.endswith(suffix)), None)
        if name is not None:
            rows += [v for v in rb.column(name).to_pylist() if v is not None]
    return rows


@pytest.fixture
def deployment(tmp_path, monkeypatch):
    """Router + sim + kinematics + intent (scripted: left for 1 s) + the tiny policy, as processes."""
    monkeypatch.setenv("TOKENSTEER_STATE_DIR", str(tmp_path / "state"))
    options = DemoOptions(direction="left", steer_s=1.0, max_steps=25, out_dir=tmp_path)
    sim_env = {"TOKENSTEER_RECORD": "false", "TOKENSTEER_VIEW_HZ": "5", "TOKENSTEER_VIEW_SIZE": "48",
               "TOKENSTEER_WIDTH": "32", "TOKENSTEER_HEIGHT": "32"}
    defs = [replace(d, environment={**d.environment, **sim_env}) if d.name == "sim" else d
            for d in demo_definitions(options, {"TOKENSTEER_BACKEND": "tiny"})]
    launcher = Launcher(defs, namespace=unique_namespace("view"), startup_timeout_s=180, report=lambda _: None)
    try:
        launcher.start()
        yield launcher
    finally:
        launcher.stop()


def test_view_saves_what_an_episode_shows(deployment, tmp_path):
    save = tmp_path / "rrd"
    view = subprocess.Popen([sys.executable, "-m", "tokensteer", "view", "--connect", deployment.router_endpoints[0],
                             "--namespace", deployment.keys.namespace, "--viewer", "none", "--save-dir", str(save)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with zenoh.open(client_settings(deployment.router_endpoints).to_config()) as session:
            deadline = time.monotonic() + 60
            while not list(session.liveliness().get(deployment.keys.alive("view"), timeout=1.0)):
                assert view.poll() is None and time.monotonic() < deadline, view.stdout.read()
            events = []
            sub = session.declare_subscriber(deployment.keys.sim_events, lambda s: events.append(
                codec.decode(s.payload.to_bytes(), EpisodeEvent)))
            cmd = EpisodeCommand.now("test", 1, action="start", task="block_bowl", seed=1, max_steps=25)
            reply = next(iter(session.get(deployment.keys.sim_episode, payload=codec.encode(cmd), timeout=30)))
            started = codec.decode(reply.ok.payload.to_bytes(), EpisodeEvent)
            deadline = time.monotonic() + 90
            while not any(e.kind == "timeout" or e.kind == "success" for e in events) and time.monotonic() < deadline:
                time.sleep(0.1)
            sub.undeclare()
        assert any(e.kind in ("timeout", "success") for e in events), [e.kind for e in events]
        time.sleep(1.0)  # the last trace is published on the policy's next tick
    finally:
        view.send_signal(signal.SIGTERM)
        out, _ = view.communicate(timeout=30)
    assert view.returncode == 0, out[-3000:]
    files = sorted(save.glob("*.rrd"))
    assert [f.stem for f in files] == [started.episode_id]
    got = read_rrd(files[0])

    # both cameras: several frames of the size the sim was asked to publish, with a picture in them
    formats = column(got["/cameras/exterior"], "format")
    buffers = column(got["/cameras/exterior"], "buffer")
    assert len(buffers) >= 3 and len(column(got["/cameras/wrist"], "buffer")) == len(buffers)
    assert formats[0][0]["width"] == 48 and formats[0][0]["height"] == 48
    image = np.asarray(buffers[-1][0], dtype=np.uint8)
    assert image.size == 48 * 48 * 3 and image.std() > 5

    # the tool path: one point per executed step, and it moved
    strips = column(got["/world/tool/path"], "strips")
    assert len(strips) >= 20
    last = np.concatenate([np.asarray(s, dtype=float).reshape(-1, 3) for s in strips[-1]])
    assert np.linalg.norm(last[-1] - last[0]) > 0.01

    # the intent: an arrow pointing left (+y) with its source and speed, cleared on release
    labels = column(got["/world/intent"], "labels")
    vectors = column(got["/world/intent"], "vectors")
    assert labels and "left" in labels[0][0] and "scripted" in labels[0][0]
    v = np.asarray(vectors[0][0])
    assert v[1] > 0 and abs(v[0]) < 1e-9
    assert column(got["/world/intent"], "is_recursive")  # the release cleared it

    # the token stream: every chunk's ids, forced positions and entropies
    forced = [np.asarray(f[0]["buffer"]) for f in column(got["/tokens/forced"], "values")]
    entropy = [np.asarray(e[0]["buffer"]) for e in column(got["/tokens/entropy"], "values")]
    docs = [d[0] for d in column(got["/tokens/stream"], "text")]
    assert len(forced) == len(entropy) == len(docs) >= 2
    assert any(f.sum() >= 1 for f in forced) and "forced" in docs[0]
    assert all(len(f) == len(e) for f, e in zip(forced, entropy))

    # the scene (objects and arm) and the episode's events
    assert column(got["/world/objects/box"], "half_sizes") and column(got["/world/robot"], "strips")
    texts = [t[0] for t in column(got["/events"], "text")]
    assert texts[0].startswith("started") and any(t.startswith(("timeout", "success")) for t in texts)
