"""What the sim publishes for viewers: the scene's geoms and link origins, and both cameras."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
from tokensteer_proto import codec
from tokensteer_proto.messages import CameraFrames, SceneState
from tokensteer_proto.settings import ServiceSettings, ZenohSettings
from tokensteer_proto.testing import unique_namespace, wait_until

from tokensteer_sim.env import SimEnv
from tokensteer_sim.service import SimService
from tokensteer_sim.settings import SimSettings
from tokensteer_sim.viewdata import SceneGeoms

from .fakes import FakePolicy, constant_chunk
from .test_service import Client, wait_until_seen


def test_scene_geoms_follow_the_physics() -> None:
    env = SimEnv("block_bowl", render=False)
    env.reset(3)
    geoms = SceneGeoms(env.model)
    fields = geoms.fields(env.physics.data)
    msg = SceneState.now("sim.t", 1, episode_id="ep", step=0, task="block_bowl", **fields)  # a valid message
    assert {"bowl"} <= set(msg.names) and sum(n.startswith("block") for n in set(msg.names)) == 4
    assert "box" in msg.kinds and "cylinder" in msg.kinds
    np.testing.assert_allclose(msg.links[-1], env.physics.tool_pos)          # the tool point is the last link
    assert msg.links.shape == (10, 3) and msg.links[0][2] < msg.links[-1][2]  # base on the table, tool above it
    block = msg.names.index(next(n for n in msg.names if n.startswith("block")))
    before = msg.positions[block].copy()
    env.physics.data.qpos[env.model.body(msg.names[block]).jntadr[0]] += 0.1  # move a block 10 cm along x
    import mujoco

    mujoco.mj_forward(env.model, env.physics.data)
    after = geoms.fields(env.physics.data)["positions"][block]
    np.testing.assert_allclose(after - before, [0.1, 0.0, 0.0], atol=1e-9)


@contextlib.contextmanager
def viewed_sim(joint_speed: float) -> Iterator[tuple[SimService, Client]]:
    """A real-time sim publishing 48 px view images at 10 Hz, a fake policy moving joint 1 at
    `joint_speed` rad/s, and the test's client of the sim (closed after)."""
    ns = unique_namespace("simview")
    sim = SimService(SimSettings(namespace=ns, zenoh=ZenohSettings(listen=["tcp/127.0.0.1:0"]), width=32, height=32,
                                 real_time=True, view_hz=10.0, view_size=48))
    with sim:
        loc = sim.listen_locators()
        with FakePolicy(ServiceSettings(namespace=ns, zenoh=ZenohSettings(connect=loc)), constant_chunk(joint_speed)):
            client = Client(sim.keys, loc)
            try:
                yield sim, client
            finally:
                client.close()


def test_the_sim_publishes_scene_and_cameras_for_viewers() -> None:
    with viewed_sim(0.3) as (sim, client):
        got: dict[str, list] = {"scene": [], "cameras": []}
        subs = [client.session.declare_subscriber(sim.keys.sim_scene, lambda s: got["scene"].append(
                    codec.decode(s.payload.to_bytes(), SceneState))),
                client.session.declare_subscriber(sim.keys.sim_cameras, lambda s: got["cameras"].append(
                    codec.decode(s.payload.to_bytes(), CameraFrames)))]
        wait_until_seen(sim, "policy")
        started = client.command(action="start", task="block_bowl", seed=0, max_steps=15)
        client.wait_for("timeout")
        wait_until(lambda: any(m.step == 15 for m in got["scene"]))  # the end's scene follows the end event
        for s in subs:
            s.undeclare()
    ours = [m for m in got["scene"] if m.episode_id == started.episode_id]
    frames = [m for m in got["cameras"] if m.episode_id == started.episode_id]
    # one at the start, ~10 Hz over the episode (1 s of steps; longer on a loaded box), one at the end:
    # a modest rate on the wall clock, not every step
    for stream in (ours, frames):
        lasted = stream[-1].stamp - stream[0].stamp
        assert 4 <= len(stream) <= 10.0 * lasted + 3, (len(stream), lasted)
    assert ours[0].step == 0 and ours[-1].step == 15
    assert frames[0].exterior_image.shape == (48, 48, 3) and frames[0].wrist_image.shape == (48, 48, 3)
    assert frames[0].exterior_image.std() > 5            # a rendered picture, not a blank
    assert np.linalg.norm(ours[-1].links[-1] - ours[0].links[-1]) > 0.01  # the arm moved (joint 1 at 0.3 rad/s)


def test_camera_images_are_rendered_only_while_a_viewer_subscribes() -> None:
    with viewed_sim(0.1) as (sim, client):
        scenes: list[SceneState] = []
        frames: list[CameraFrames] = []
        scene_sub = client.session.declare_subscriber(sim.keys.sim_scene, lambda s: scenes.append(
            codec.decode(s.payload.to_bytes(), SceneState)))
        wait_until_seen(sim, "policy")
        client.command(action="start", task="block_bowl", seed=0, max_steps=600)
        # a scene viewer only: scenes go out, no camera images are rendered for nobody
        wait_until(lambda: sim.counters.snapshot().get("view_images_unwatched", 0) >= 3 and len(scenes) >= 3)
        cameras_sub = client.session.declare_subscriber(sim.keys.sim_cameras, lambda s: frames.append(
            codec.decode(s.payload.to_bytes(), CameraFrames)))
        wait_until(lambda: len(frames) >= 2)  # a camera viewer: rendered and published again
        unwatched = sim.counters.snapshot()["view_images_unwatched"]
        cameras_sub.undeclare()
        wait_until(lambda: sim.counters.snapshot()["view_images_unwatched"] > unwatched)  # nobody again
        client.command(action="stop")
        scene_sub.undeclare()
    assert frames[0].exterior_image.shape == (48, 48, 3) and frames[0].exterior_image.std() > 5
