"""A recorded episode loads with LeRobot offline and matches what was executed."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import time
from pathlib import Path

import numpy as np
import pytest
from tokensteer_proto.settings import ServiceSettings, ZenohSettings

from tokensteer_sim.recorder import DIRECTIONS, INCOMPLETE, EpisodeRecorder, StepRecord, clean_incomplete, load_episode
from tokensteer_sim.service import SimService
from tokensteer_sim.settings import SimSettings

from .fakes import FakePolicy
from .test_service import Client, wait_until_seen


def varying(obs) -> np.ndarray:
    k = np.arange(10)[:, None]
    j = np.arange(8)[None, :]
    a = 0.2 * np.sin(0.3 * (obs.step + k) + j)
    a[:, 7] = 1.0 if obs.step >= 8 else 0.0
    return a


def test_recorded_episode_matches_execution(tmp_path: Path) -> None:
    ns = f"simrec{int(time.time() * 1000) % 10**8}"
    sim = SimService(SimSettings(namespace=ns, width=40, height=32, real_time=False, record=True, record_root=tmp_path,
                                 zenoh=ZenohSettings(listen=["tcp/127.0.0.1:0"])))
    with sim:
        loc = sim.listen_locators()
        with FakePolicy(ServiceSettings(namespace=ns, zenoh=ZenohSettings(connect=loc)), varying, steered=True) as policy:
            client = Client(sim.keys, loc)
            wait_until_seen(sim, "policy")
            started = client.command(action="start", task="block_bowl", seed=5, max_steps=20)
            recorded = client.wait_for("recorded", timeout=60)
            states = {s.step: s for s in client.states if s.episode_id == started.episode_id}
            client.close()
    assert recorded.episode_id == started.episode_id and recorded.detail["frames"] == 20
    ds = load_episode(tmp_path, started.episode_id)
    assert len(ds) == 20 and ds.num_episodes == 1
    obs_by_step = {o.step: o for o in policy.observations}
    assert sorted(obs_by_step) == [0, 8, 16]
    for i in range(20):
        frame = ds[i]
        start = 8 * (i // 8)
        expected = varying(obs_by_step[start])[i - start]
        assert np.allclose(frame["action"].numpy(), expected, atol=1e-6)
        assert np.allclose(frame["observation.state"].numpy()[:7], states[i].joint_position, atol=1e-5)
        assert frame["task"] == "pick up the block and place it in the bowl"
        assert int(frame["steering.steered"]) == 1 and int(frame["steering.window_width"]) == 2
        assert DIRECTIONS[int(frame["steering.direction"])] == "left" and int(frame["hold"]) == 0
        if i == start:  # the first frame of a chunk is exactly the observation the policy saw
            image = (frame["observation.images.exterior"].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
            assert np.array_equal(image, obs_by_step[start].exterior_image)
    assert not any((tmp_path / INCOMPLETE).iterdir())


def test_interrupted_episode_is_absent_and_earlier_ones_load(tmp_path: Path) -> None:
    def rec(i: int) -> StepRecord:
        img = np.full((16, 16, 3), i, np.uint8)
        return StepRecord(img, img, np.zeros(7), 0.0, np.zeros(7), np.zeros(7), np.full(8, 0.01 * i), False, i)

    done = EpisodeRecorder(tmp_path, "ep-a", 15, 16, 16)
    for i in range(5):
        done.add(rec(i), "x")
    done.finish()
    crashed = EpisodeRecorder(tmp_path, "ep-b", 15, 16, 16)
    for i in range(3):
        crashed.add(rec(i), "x")
    # "kill": the process dies here; nothing of ep-b is published
    assert not (tmp_path / "ep-b").exists()
    assert clean_incomplete(tmp_path) == 1
    assert len(load_episode(tmp_path, "ep-a")) == 5
    with pytest.raises(FileExistsError):
        EpisodeRecorder(tmp_path, "ep-a", 15, 16, 16)
