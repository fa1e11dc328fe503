"""Sim watchdog with real processes over Zenoh: a policy that stops answering (SIGSTOP, SIGKILL)
leaves the arm still within one control period after the chunk deadline, and every episode record
stays loadable — also when the sim itself is killed mid-episode.

The recording variants are `slow`: a recording sim imports LeRobot's dataset package (~20 s on
this 2-core machine, more under load). Run them with `pytest tests/test_sim_watchdog.py -m slow`.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tokensteer_proto import codec
from tokensteer_proto.messages import EpisodeCommand, EpisodeEvent, RobotState
from tokensteer_proto.settings import ZenohSettings, startup_timeout_s
from tokensteer_proto.testing import LAG_S, RouterProcess, service_env, unique_namespace, wait_alive, wait_until
from tokensteer_proto.keys import Keys

REPO = Path(__file__).resolve().parents[1]
# the module's sim starts inside the first test: up to the start deadline on a loaded machine
pytestmark = [pytest.mark.e2e, pytest.mark.timeout(startup_timeout_s() + 120)]
PERIOD = 1.0 / 15.0
DEADLINE_S = 0.3


def _import_lerobot() -> None:
    import logging

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    import lerobot.datasets.lerobot_dataset  # noqa: F401


class Rig:
    def __init__(self, router: list[str], namespace: str, root: Path, record: bool) -> None:
        self.router, self.namespace, self.root = router, namespace, root
        self.keys = Keys(namespace)
        self.session = zenoh.open(ZenohSettings(mode="client", connect=router).to_config())
        self.states: list[RobotState] = []
        self.events: list[EpisodeEvent] = []
        self._subs = [
            self.session.declare_subscriber(self.keys.robot_state, lambda s: self.states.append(codec.decode(s.payload.to_bytes(), RobotState))),
            self.session.declare_subscriber(self.keys.sim_events, lambda s: self.events.append(codec.decode(s.payload.to_bytes(), EpisodeEvent))),
        ]
        env = service_env(router, namespace, "sim0", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), HF_HUB_OFFLINE="1",
                          TOKENSTEER_WIDTH="32", TOKENSTEER_HEIGHT="32", TOKENSTEER_REAL_TIME="true",
                          TOKENSTEER_CHUNK_TIMEOUT_S=str(DEADLINE_S), TOKENSTEER_RECORD=str(record).lower(), TOKENSTEER_RECORD_ROOT=str(root))
        self.record = record
        self.sim = subprocess.Popen([sys.executable, "-m", "tokensteer_sim"], env=env, cwd=REPO,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def policy(self, name: str) -> subprocess.Popen:
        env = service_env(self.router, self.namespace, name)
        proc = subprocess.Popen([sys.executable, str(REPO / "tests/support/sim_fake_policy.py")], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_alive(self.session, self.keys.alive("policy", name), proc=proc)
        return proc

    def command(self, timeout: float = 60.0, **fields) -> EpisodeEvent:
        cmd = EpisodeCommand.now("test", 1, **fields)
        for reply in self.session.get(self.keys.sim_episode, payload=codec.encode(cmd), timeout=timeout):
            if reply.ok is not None:
                return codec.decode(reply.ok.payload.to_bytes(), EpisodeEvent)
            raise AssertionError(reply.err.payload.to_string())
        raise AssertionError("no reply from the sim")

    def wait_event(self, episode_id: str, kind: str, timeout: float = LAG_S, noticed_after: float = 0.0) -> EpisodeEvent:
        """The first `kind` event of the episode (a hold: the first one the sim noticed after `noticed_after`)."""
        return wait_until(lambda: next((e for e in list(self.events) if e.episode_id == episode_id and e.kind == kind
                                        and e.detail.get("noticed_wall", noticed_after) >= noticed_after), None),
                          timeout, lambda: f"no {kind} for {episode_id}: {[(e.episode_id, e.kind) for e in self.events]}")

    def wait_moving(self, episode_id: str, timeout: float = LAG_S) -> None:
        def moving() -> bool:
            recent = [s for s in self.states[-3:] if s.episode_id == episode_id]
            return len(recent) == 3 and all(abs(s.joint_velocity[0] - 0.4) < 0.03 for s in recent)

        wait_until(moving, timeout, "the arm never moved under the fake policy")

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()
        if self.sim.poll() is None:
            self.sim.terminate()
            try:
                self.sim.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.sim.kill()


def _rig(tmp_path_factory, record: bool):
    loader = threading.Thread(target=_import_lerobot, daemon=True)
    if record:
        loader.start()  # the test process's LeRobot import overlaps the sim's start-up
    with RouterProcess() as router:
        r = Rig(router, unique_namespace("simwd"), tmp_path_factory.mktemp("episodes"), record)
        wait_alive(r.session, r.keys.alive("sim", "sim0"), proc=r.sim)
        end = time.monotonic() + startup_timeout_s()
        while True:  # the episode queryable is declared once setup (and its LeRobot import) is done
            try:
                r.command(action="stop", timeout=2.0)
                break
            except AssertionError:
                if time.monotonic() > end or r.sim.poll() is not None:
                    raise
                time.sleep(0.2)
        if record:
            loader.join()
        yield r
        r.close()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A sim process (15 Hz wall clock, not recording) behind a private router."""
    yield from _rig(tmp_path_factory, record=False)


@pytest.fixture(scope="module")
def rec_rig(tmp_path_factory):
    """The same, recording every episode as a LeRobotDataset."""
    yield from _rig(tmp_path_factory, record=True)


def _check_hold(rig: Rig, freeze) -> None:
    """Freeze or kill the policy mid-episode. Checked in control steps, not wall-clock bounds (this
    runs on loaded shared machines, where a starved sim steps late but never steps wrong): no step
    after the chunk deadline executes an action, at most the chunk in hand and one more in flight are
    executed after the fault, and the loop goes on holding still. The latencies are printed."""
    policy = rig.policy(f"p{int(time.time() * 1000) % 10**6}")
    try:
        started = rig.command(action="start", task="block_bowl", seed=3, max_steps=100_000)
        rig.wait_moving(started.episode_id)
        freeze(policy)
        stopped_at = time.time()
        # the hold the freeze caused: on a loaded box a slow reply may have made the sim hold (and then
        # move again, rightly) before it, and that hold's deadline says nothing about the fault
        hold = rig.wait_event(started.episode_id, "hold", timeout=LAG_S, noticed_after=stopped_at)
        deadline = hold.detail["deadline_wall"]
        ours = lambda: [s for s in list(rig.states) if s.episode_id == started.episode_id]  # noqa: E731
        wait_until(lambda: len([s for s in ours() if s.stamp >= deadline]) >= 12,  # the loop keeps running, holding
                   message=lambda: f"the sim stopped stepping after the hold: {len(ours())} states")
        states = ours()
        after = [s for s in states if s.stamp >= deadline]
        assert all(s.holding for s in after), "an action was executed after the chunk deadline"
        executed = [s for s in states if s.stamp >= stopped_at and not s.holding]
        assert len(executed) <= 2 * started.detail["execute_steps"], len(executed)
        # still from the second held step on (the first may carry the last action's momentum);
        # never re-executes the last chunk: no motion at all
        assert all(np.max(np.abs(s.joint_velocity)) < 0.05 for s in sorted(after, key=lambda s: s.step)[1:])
        print(f"[watchdog] deadline {1000 * (deadline - stopped_at):.0f} ms after the fault, "
              f"noticed {1000 * (hold.detail['noticed_wall'] - deadline):.0f} ms after it, {len(executed)} steps executed after the fault")
        rig.command(action="stop")
        if not rig.record:
            return
        recorded = rig.wait_event(started.episode_id, "recorded", timeout=30)
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        ds = LeRobotDataset(started.episode_id, root=rig.root / started.episode_id)
        assert len(ds) == recorded.detail["frames"] > 10
        holds = np.array([int(ds[i]["hold"]) for i in range(len(ds))])
        assert holds[-5:].all() and not holds[:5].all()
    finally:
        for sig in (signal.SIGCONT, signal.SIGKILL):
            try:
                policy.send_signal(sig)
            except ProcessLookupError:
                pass
        policy.wait(timeout=10)


def test_frozen_policy_sigstop(rig: Rig) -> None:
    _check_hold(rig, lambda p: p.send_signal(signal.SIGSTOP))


def test_killed_policy_sigkill(rig: Rig) -> None:
    _check_hold(rig, lambda p: p.kill())


@pytest.mark.slow
def test_frozen_policy_sigstop_recorded(rec_rig: Rig) -> None:
    _check_hold(rec_rig, lambda p: p.send_signal(signal.SIGSTOP))


@pytest.mark.slow
def test_killed_policy_sigkill_recorded(rec_rig: Rig) -> None:
    _check_hold(rec_rig, lambda p: p.kill())


@pytest.mark.slow
def test_killed_sim_leaves_earlier_episodes_loadable(rec_rig: Rig) -> None:
    rig = rec_rig
    policy = rig.policy("pz")
    try:
        started = rig.command(action="start", task="block_bowl", seed=4, max_steps=100_000)
        rig.wait_moving(started.episode_id)
        rig.sim.kill()
        rig.sim.wait(timeout=10)
    finally:
        policy.kill()
        policy.wait(timeout=10)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    assert not (rig.root / started.episode_id).exists()  # the interrupted episode is absent
    finished = [p for p in rig.root.iterdir() if not p.name.startswith(".")]
    assert len(finished) >= 2
    for path in finished:
        assert len(LeRobotDataset(path.name, root=path)) > 0
