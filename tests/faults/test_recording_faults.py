"""Episode records survive process faults: complete when the episode ended, cleanly absent when the
sim died in it. `slow`: a recording sim imports LeRobot's dataset writer, which takes minutes to
start on a loaded 2-core machine. Run: `./run test tests/faults -m slow`.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from .conftest import WAIT_S, Deployment, Measurements

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(1200)]


def test_records_are_complete_or_absent_across_policy_and_sim_faults(recording_deployment: Deployment, measured: Measurements) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    d = recording_deployment
    # 1. the policy is killed mid-episode: the arm holds, the record keeps every step, holds included
    held = d.start_episode(seed=11)
    t0 = time.time()
    os.kill(d.pid("policy"), signal.SIGKILL)
    d.event(held.episode_id, "hold", t0, WAIT_S)
    time.sleep(1.0)
    d.command(action="stop")
    recorded = d.event(held.episode_id, "recorded", t0, 120)
    d.restart("policy")
    # 2. the sim is killed mid-episode: that episode must be absent, not half-written
    lost = d.start_episode(seed=12)
    os.kill(d.pid("sim"), signal.SIGKILL)
    d.wait_line("sim: killed by SIGKILL", t0, WAIT_S)
    d.restart("sim")  # its start removes what the killed sim left under .incomplete/

    ds = LeRobotDataset(held.episode_id, root=d.record_root / held.episode_id)
    steps = max(s.step for s in d.states.since(0) if s.episode_id == held.episode_id)
    holds = np.array([bool(ds[i]["hold"]) for i in range(len(ds))])
    assert len(ds) == recorded.detail["frames"] == steps and holds[-5:].all() and not holds[:5].all()
    assert not (d.record_root / lost.episode_id).exists()
    assert not any((d.record_root / ".incomplete").glob("*"))
    measured.add("records across a policy SIGKILL and a sim SIGKILL", "complete (every step, holds marked) / cleanly absent",
                 frames=len(ds), steps=steps, held_frames=int(holds.sum()), interrupted_present=0)
