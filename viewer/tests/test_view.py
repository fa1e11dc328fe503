"""`tokensteer view` over real processes: a short steered episode is saved as an .rrd file, read
back with rerun's own reader, and holds the camera images, the tool path, the intent arrow and
the token stream; the served web viewer, opened in headless Chromium, shows the camera image."""

from __future__ import annotations

import collections
import importlib.util
import json
import signal
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from tokensteer_proto import codec
from tokensteer_proto.messages import CameraFrames

from tokensteer.client import Deployment, PolicySetup, SimSetup
from tokensteer.demo import DemoOptions, demo_settings
from tokensteer_proto.testing import free_port, unique_namespace, wait_until

# Deadlines catch hangs; on a loaded 2-core box five processes importing torch and rerun take minutes
# to come up (a process that dies is seen at once), so they are generous.
STARTUP_S, EPISODE_S, SCREENSHOT_S = 600.0, 300.0, 600.0
STEPS = 120
MATCH = 0.85
"""camera_match above which the camera image is on the screen (a real rerun rendering scored 0.95-0.98, an
empty viewer 0.45)."""
"""Episode length: long enough for the arm to move even when each decode takes a second."""
pytestmark = [pytest.mark.e2e, pytest.mark.timeout(1800)]
_spec = importlib.util.spec_from_file_location("cdp_screenshot", Path(__file__).parents[2] / "tests/support/cdp_screenshot.py")
cdp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cdp)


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


@dataclass
class Recorded:
    episode_id: str
    rrd: Path
    view_log: Path
    view_exit: int | None
    screenshot: Path | None
    """The served web viewer in headless Chromium (None without Chromium)."""
    screenshot_error: str | None
    frame: np.ndarray | None
    """The newest exterior camera image the sim had published when the screenshot was taken."""


def camera_match(png: bytes, frame: np.ndarray) -> float:
    """How well some region of the screenshot matches the camera image, scaled as a viewer scales
    it to fit its panel (best normalised cross-correlation over scales; 1 is a perfect match)."""
    import cv2

    shot = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    width = 480  # searched at a reduced size: cheap, and the image still has its structure there
    shot = cv2.resize(shot, (width, round(width * shot.shape[0] / shot.shape[1])), interpolation=cv2.INTER_AREA)
    template0 = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    best, side = -1.0, 12.0
    while side < min(shot.shape):  # displayed sizes 6 % apart
        w, h = round(side), round(side * frame.shape[0] / frame.shape[1])
        template = cv2.resize(template0, (w, h), interpolation=cv2.INTER_AREA)
        best = max(best, float(cv2.matchTemplate(shot, template, cv2.TM_CCOEFF_NORMED).max()))
        side *= 1.06
    return best


def _wait(condition, timeout_s: float, what: str, proc: subprocess.Popen | None = None, log: Path | None = None) -> None:
    """`wait_until`, ended at once (with the view's log) when the view exits first."""
    def done() -> bool:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the view exited ({proc.returncode}): {log.read_text()[-3000:] if log else ''}")
        return bool(condition())

    wait_until(done, timeout_s, lambda: what + (f": {log.read_text()[-3000:]}" if log else ""), interval_s=0.2)


def _logged(log: Path, msg: str, **fields: object) -> bool:
    """Whether the view's JSON log has a line `msg` with these fields."""
    for line in log.read_text().splitlines():
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        if entry.get("msg") == msg and all(entry.get(k) == v for k, v in fields.items()):
            return True
    return False


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Recorded:
    """Router + sim + kinematics + intent (scripted: left for 3 s) + the tiny policy as processes, and
    `tokensteer view` serving the web viewer and saving .rrd files; one episode of STEPS steps (8 s) is
    run; with Chromium, the served viewer is shot until it shows the newest camera image. Then the view
    is stopped (the tests check it stopped cleanly) and the deployment with it."""
    tmp = tmp_path_factory.mktemp("view")
    options = DemoOptions(direction="left", steer_s=3.0, max_steps=STEPS, out_dir=tmp)  # 3 s: several chunks even at 1 s a decode
    # a decode on a starved CPU can take a second: past the sim's 0.5 s chunk deadline the arm holds (as it
    # should) and the path would not move, so the deadlines are raised for this test
    settings = demo_settings(options, policy=PolicySetup(tiny=True, infer_max_wait_s=2.0),
                             sim=SimSetup(record=False, view_hz=5, view_size=48, camera_size=32, chunk_timeout_s=3.0))
    settings = replace(settings, namespace=unique_namespace("view"), startup_timeout_s=STARTUP_S)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOKENSTEER_STATE_DIR", str(tmp / "state"))
        dep = Deployment(settings, report=lambda _: None, sender="test")
        view = None
        try:
            dep.start()
            save, log = tmp / "rrd", tmp / "view.log"
            grpc, web = free_port(), free_port()
            with open(log, "w") as out:
                view = subprocess.Popen([sys.executable, "-m", "tokensteer", "view", "--connect", dep.router_endpoints[0],
                                         "--namespace", dep.keys.namespace, "--viewer", "web", "--grpc-port", str(grpc),
                                         "--web-port", str(web), "--save-dir", str(save)], stdout=out, stderr=subprocess.STDOUT)
            frames: list[CameraFrames] = []
            shot, shot_error = None, None
            session = dep.session
            sub = session.declare_subscriber(dep.keys.sim_cameras, lambda s: frames.append(
                codec.decode(s.payload.to_bytes(), CameraFrames)))
            _wait(lambda: list(session.liveliness().get(dep.keys.alive("view"), timeout=1.0)), STARTUP_S,
                  "the view alive", view, log)
            started = dep.start_episode("block_bowl", 1, max_steps=STEPS)
            # the view says so once the episode's end is in its file (flushed)
            _wait(lambda: _logged(log, "episode recorded", episode=started.episode_id), EPISODE_S, "the episode recorded",
                  view, log)
            if cdp.chromium_path() is not None:  # the viewer a person opens over SSH, in a real browser
                url = next(json.loads(l)["web"] for l in log.read_text().splitlines() if l.startswith("{") and '"web"' in l)
                shot = tmp / "view.png"
                try:
                    cdp.screenshot(url, shot, wait_s=5.0, size=(1280, 800), timeout_s=SCREENSHOT_S,
                                   until=lambda png: camera_match(png, frames[-1].exterior_image) > MATCH)
                except Exception as exc:  # reported by the screenshot's own test
                    shot_error = f"{type(exc).__name__}: {exc}"
            sub.undeclare()
        finally:
            if view is not None:
                view.send_signal(signal.SIGTERM)
                try:
                    view.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    view.kill()
                    view.wait()
            dep.stop()
        files = sorted(save.glob("*.rrd"))
        assert [f.stem for f in files] == [started.episode_id]
        yield Recorded(started.episode_id, files[0], log, view.returncode, shot, shot_error,
                       frames[-1].exterior_image if frames else None)


def test_view_saves_what_an_episode_shows(recorded):
    assert recorded.view_exit == 0, recorded.view_log.read_text()[-3000:]
    got = read_rrd(recorded.rrd)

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


def test_web_viewer_shows_the_camera_image(recorded):
    if recorded.screenshot is None:
        pytest.skip("needs headless Chromium (Debian package `chromium`; `./run test` installs it)")
    assert recorded.screenshot_error is None, recorded.screenshot_error
    png = recorded.screenshot.read_bytes()
    score = camera_match(png, recorded.frame)
    assert score > MATCH, f"the exterior camera image is not in the screenshot (best match {score:.2f}): {recorded.screenshot}"
