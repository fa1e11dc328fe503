"""Many robots, one policy: two robots started by the launcher and a third that joins the router
with settings only (as a sim on another machine would), each running its own trial at the same
time against the one policy service, which decodes their queries in shared batches.

Real processes over a real Zenoh router on 127.0.0.1, the shipped embedded policy, MuJoCo. Each
robot's record must be the one its trial gets alone in one process (`tokensteer eval`'s loop):
robots do not see each other's steering, and a batched row is the row decoded alone.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("tokensteer_policy")
from tokensteer.client.environment import service_definitions  # noqa: E402
from tokensteer.experiments.run import run_trials  # noqa: E402
from tokensteer.experiments.runner import DeploymentOptions, TrialRunner  # noqa: E402
from tokensteer_proto.testing import wait_until  # noqa: E402

from .test_experiments import _in_process, _same_episode, _trial  # noqa: E402

pytestmark = pytest.mark.e2e

CASES = [(10000, "left"), (10001, None), (10002, "forward")]
"""One trial a robot, all at once: steered left, autonomous, steered forward."""
MAX_STEPS = 48
"""A whole number of chunks (execute 4): the in-process loop ends on a chunk boundary."""
REMOTE = "lab2"
"""The joining robot's id: any key chunk, not only a number."""


def _join_remotely(options: DeploymentOptions, router: list[str], namespace: str, log_dir: Path) -> list[subprocess.Popen]:
    """Robot REMOTE's sim, intent and kinematics, started outside the launcher from settings
    alone: the namespace, the robot id, the router's endpoint, sim time — what a second machine sets."""
    procs = []
    for d in service_definitions(options.settings()):
        if d.name not in ("kinematics", "intent", "sim"):
            continue
        env = {**os.environ, **d.environment, "TOKENSTEER_NAMESPACE": namespace, "TOKENSTEER_ROBOT": REMOTE,
               "TOKENSTEER_INSTANCE": f"{d.name}-{REMOTE}", "TOKENSTEER_ZENOH__MODE": "client",
               "TOKENSTEER_ZENOH__CONNECT": json.dumps(router), "TOKENSTEER_USE_SIM_TIME": "true",
               "TOKENSTEER_LOCKSTEP": "true", "PYTHONUNBUFFERED": "1"}
        command = [sys.executable if part == "python" else part for part in d.command]
        log = open(log_dir / f"{d.name}-{REMOTE}.log", "ab")
        procs.append(subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      start_new_session=True))
    return procs


def test_three_robots_one_policy_each_trial_as_alone(tmp_path):
    expected = _in_process(CASES, MAX_STEPS)
    options = DeploymentOptions(robots=2)
    with options.deployment(report=lambda line: None) as dep:
        remote = _join_remotely(options, dep.router_endpoints, dep.keys.namespace, tmp_path)
        counters = dep.counters("policy")
        try:
            dep.wait_ready([f"{n}-{REMOTE}" for n in ("kinematics", "intent", "sim")], by="instance")
            robots = [dep.robot(0), dep.robot(1), dep.robot(REMOTE)]
            runners = [TrialRunner(r) for r in robots]
            records: dict[str, dict] = {}
            try:
                run_trials(runners, [_trial(s, d, MAX_STEPS) for s, d in CASES],
                           lambda trial, rec: records.__setitem__(trial.key, rec), report=lambda line: None)
            finally:
                for r in runners:
                    r.close()
            wait_until(lambda: counters.latest().get("batch_passes", 0) > 0, 10.0, "a policy heartbeat with batch counters")
            policy_counters = counters.latest()
        finally:
            counters.close()
            for p in remote:
                p.terminate()
            for p in remote:
                p.wait(timeout=20)

    for (seed, direction), alone in zip(CASES, expected, strict=True):
        _same_episode(records[f"s{seed}-{direction}"], alone)
    # the three episodes overlapped: some passes decoded rows of more than one robot
    assert policy_counters["batch_rows"] > policy_counters["batch_passes"], policy_counters
    assert policy_counters.get("stale_queries", 0) == 0
