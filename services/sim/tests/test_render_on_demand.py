"""The cameras render only what is read (an observation, a recorded frame, the view), and what is
read is the same, bit for bit, as when every control step rendered."""

from __future__ import annotations

import numpy as np
import pytest

from tokensteer_sim.env import SimEnv
from tokensteer_sim.render import Cameras

from .fakes import constant_chunk
from .test_service import rig  # noqa: F401  (the sim + fake policy + client fixture)


def _actions(n: int, seed: int = 0) -> np.ndarray:
    a = np.random.default_rng(seed).uniform(-0.6, 0.6, (n, 8))
    a[:, 7] = (np.arange(n) // 7) % 2  # the gripper closes and opens
    return a


@pytest.mark.parametrize("task", ["block_bowl", "drawer"])
def test_frames_read_are_the_same_whether_or_not_the_steps_between_rendered(task):
    every, on_demand = SimEnv(task, 40, 32), SimEnv(task, 40, 32)
    try:
        a, b = every.reset(3), on_demand.reset(3, render=False)
        assert b.exterior is None and b.wrist is None
        read = 0
        for i, action in enumerate(_actions(36)):
            a = every.step(action)
            due = i % 4 == 3  # an observation every 4th step (execute 4)
            b = on_demand.step(action, render=due)
            np.testing.assert_array_equal(a.state.q, b.state.q)
            if due:
                read += 1
                np.testing.assert_array_equal(a.exterior, b.exterior)
                np.testing.assert_array_equal(a.wrist, b.wrist)
            else:
                assert b.exterior is None
        assert read == 9 and every.physics.data.time == on_demand.physics.data.time
        np.testing.assert_array_equal(every.physics.data.qpos, on_demand.physics.data.qpos)
    finally:
        every.close()
        on_demand.close()


@pytest.mark.parametrize("rig", [(constant_chunk(0.3), {"chunk_timeout_s": 2.0, "view_hz": 0.0})], indirect=True)
def test_the_service_renders_only_the_observations_and_they_are_the_ones_every_step_rendering_gives(rig, monkeypatch):  # noqa: F811
    sim, policy, client = rig
    renders: list[int] = []
    both = Cameras.both

    def counted(self, data):
        if sim.env is not None and self is sim.env.cameras:
            renders.append(sim.env.step_count)
        return both(self, data)

    monkeypatch.setattr(Cameras, "both", counted)
    started = client.command(action="start", task="block_bowl", seed=2, max_steps=24)
    assert started.kind == "started"
    client.wait_for("timeout")
    steps = [o.step for o in policy.observations]
    assert len(steps) >= 3 and renders == steps  # one render per observation (no view here), none for the 24 control steps
    holding = {st.step: st.holding for st in client.states if st.episode_id == started.episode_id}
    reference = SimEnv("block_bowl", 32, 32)  # the old loop: every control step rendered
    try:
        frame = reference.reset(2)
        chunk = np.zeros(8)
        chunk[0] = 0.3  # the fake policy's constant chunk
        for obs in policy.observations:
            while reference.step_count < obs.step:
                frame = reference.step(None if holding[reference.step_count + 1] else chunk)
            np.testing.assert_array_equal(frame.exterior, obs.exterior_image)
            np.testing.assert_array_equal(frame.wrist, obs.wrist_image)
    finally:
        reference.close()
