"""The robot loop over real Zenoh sessions (in one process): chunks, the watchdog, episode control."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
import zenoh
from tokensteer_proto import codec
from tokensteer_proto.messages import EpisodeCommand, EpisodeEvent, RobotState, SimTime
from tokensteer_proto.runtime import Service
from tokensteer_proto.settings import ServiceSettings, ZenohSettings
from tokensteer_proto.testing import LAG_S, wait_until

from tokensteer_sim.errors import RenderError
from tokensteer_sim.service import SimService
from tokensteer_sim.settings import SimSettings
from tokensteer_sim.tasks import make_task

from .fakes import FakePolicy, constant_chunk

_ns = itertools.count()


class Client:
    """The test's own Zenoh session: sends commands, collects states and events."""

    def __init__(self, keys, locators: list[str]) -> None:
        self.keys = keys
        self.session = zenoh.open(ZenohSettings(connect=locators).to_config())
        self.states: list[RobotState] = []
        self.events: list[EpisodeEvent] = []
        self._subs = [
            self.session.declare_subscriber(keys.robot_state, lambda s: self.states.append(codec.decode(s.payload.to_bytes(), RobotState))),
            self.session.declare_subscriber(keys.sim_events, lambda s: self.events.append(codec.decode(s.payload.to_bytes(), EpisodeEvent))),
        ]

    def command(self, **fields) -> EpisodeEvent | str:
        cmd = EpisodeCommand.now("test", 1, **fields)
        for reply in self.session.get(self.keys.sim_episode, payload=codec.encode(cmd), timeout=20.0):
            if reply.ok is not None:
                return codec.decode(reply.ok.payload.to_bytes(), EpisodeEvent)
            return reply.err.payload.to_string()
        return "no reply"

    def wait_for(self, kind: str, timeout: float = LAG_S) -> EpisodeEvent:
        return wait_until(lambda: next((e for e in list(self.events) if e.kind == kind), None), timeout,
                          lambda: f"no {kind} event; got {[e.kind for e in self.events]}")

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def wait_until_seen(sim: SimService, service: str, timeout: float = LAG_S) -> None:
    """Block until the sim's own session sees `service`'s liveliness token (so queries can reach it:
    a service declares its queryables before its token, on the same link)."""
    wait_until(lambda: any(r.ok is not None for r in sim.session.liveliness().get(sim.keys.alive(service, "*"), timeout=0.5)),
               timeout, f"{service} never came up")


@pytest.fixture
def rig(request):
    """A sim service, a fake policy and a client, in a fresh namespace."""
    make, sim_overrides, *rest = request.param if hasattr(request, "param") else (constant_chunk(0.3), {})
    spec = rest[0] if rest else None
    ns = f"simtest{next(_ns)}x{int(time.time() * 1000) % 10**8}"
    settings = {"width": 32, "height": 32, "real_time": False, "chunk_timeout_s": 0.4, **sim_overrides}
    sim = SimService(SimSettings(namespace=ns, zenoh=ZenohSettings(listen=["tcp/127.0.0.1:0"]), **settings))
    with sim:
        loc = sim.listen_locators()
        policy = FakePolicy(ServiceSettings(namespace=ns, zenoh=ZenohSettings(connect=loc)), make, spec=spec)
        with policy:
            client = Client(sim.keys, loc)
            wait_until_seen(sim, "policy")
            yield sim, policy, client
            client.close()


def test_executes_first_n_of_each_chunk_and_times_out(rig) -> None:
    sim, policy, client = rig
    started = client.command(action="start", task="block_bowl", seed=0, max_steps=24)
    assert isinstance(started, EpisodeEvent) and started.kind == "started"
    end = client.wait_for("timeout")
    assert end.step == 24
    assert [o.step for o in policy.observations] == [0, 8, 16]  # 8 of each 10-step chunk, then re-query
    moving = [s for s in client.states if s.episode_id == started.episode_id and s.step > 0]
    assert len(moving) == 24 and all(abs(s.joint_velocity[0] - 0.3) < 0.02 for s in moving[2:])


def test_each_task_keeps_its_own_step_limit_unless_the_command_sets_one(rig) -> None:
    """drawer and sponge_swap run 900 steps, the block tasks 600 (`tokensteer eval`'s limits); a
    command's max_steps overrides the task's."""
    sim, policy, client = rig
    for task in ("drawer", "sponge_swap", "block_bowl"):
        started = client.command(action="start", task=task, seed=0)
        assert isinstance(started, EpisodeEvent), started
        assert started.detail["max_steps"] == sim.episode.max_steps == make_task(task).max_steps
    assert make_task("drawer").max_steps == 900 and make_task("block_bowl").max_steps == 600
    started = client.command(action="start", task="drawer", seed=0, max_steps=5)
    assert started.detail["max_steps"] == 5
    end = client.wait_for("timeout")
    assert (end.episode_id, end.step) == (started.episode_id, 5)


@pytest.mark.parametrize("rig", [(constant_chunk(0.3), {"max_steps": 40})], indirect=True)
def test_a_deployment_step_limit_overrides_the_tasks_and_a_command_overrides_it(rig) -> None:
    sim, policy, client = rig
    assert client.command(action="start", task="drawer", seed=0).detail["max_steps"] == 40
    assert client.command(action="start", task="drawer", seed=0, max_steps=7).detail["max_steps"] == 7


def _alternating():
    calls = itertools.count()

    def make(obs):
        return None if next(calls) % 2 else np.tile(np.r_[0.3, np.zeros(7)], (10, 1))

    return make


@pytest.mark.parametrize("rig", [(_alternating(), {})], indirect=True)
def test_invalid_chunk_holds_and_never_replays(rig) -> None:
    sim, policy, client = rig
    client.command(action="start", task="block_bowl", seed=0, max_steps=20)
    client.wait_for("timeout")
    hold = client.wait_for("hold")
    assert "invalid" in hold.detail["reason"]
    # step 8 was answered with an invalid chunk: step 9 is a held step, not the last chunk again
    held = [s for s in client.states if s.step == 9][0]
    assert held.holding and np.max(np.abs(held.joint_velocity)) < 0.05
    assert client.wait_for("resumed")


@pytest.mark.parametrize("rig", [(constant_chunk(1.5), {})], indirect=True)
def test_out_of_range_chunk_is_refused(rig) -> None:
    sim, policy, client = rig
    client.command(action="start", task="block_bowl", seed=0, max_steps=3)
    client.wait_for("timeout")
    assert "outside" in client.wait_for("hold").detail["reason"]
    assert all(s.holding and np.allclose(s.joint_velocity, 0, atol=1e-3) for s in client.states if s.step > 0)


@pytest.mark.parametrize("rig", [(constant_chunk(0.3, horizon=5), {}, {})], indirect=True)
def test_chunk_of_another_length_than_the_spec_is_refused(rig) -> None:
    """The policy announced 10-step chunks: a 5-step one (truncated, or not the policy's) is never executed."""
    sim, policy, client = rig
    client.command(action="start", task="block_bowl", seed=0, max_steps=3)
    client.wait_for("timeout")
    assert "a 5-step chunk for spec fake" in client.wait_for("hold").detail["reason"]
    assert all(s.holding and np.allclose(s.joint_velocity, 0, atol=1e-3) for s in client.states if s.step > 0)


def test_a_bad_command_does_not_end_the_running_episode(rig) -> None:
    """Found by the hostile-input suite: a start with an unknown task stopped the episode running."""
    sim, policy, client = rig
    started = client.command(action="start", task="block_bowl", seed=0, max_steps=100_000)
    for bad in ({"action": "start", "task": "no_such_task"}, {"action": "start", "task": "block_bowl", "instruction": "juggle"},
                {"action": "reset", "task": "no_such_task"}):
        assert client.command(**bad).startswith("TaskError: ")
    assert sim.episode is not None and sim.episode.episode_id == started.episode_id
    assert not [e for e in client.events if e.kind == "stopped"]


def test_bad_commands_are_typed_errors_and_nothing_starts(rig) -> None:
    sim, policy, client = rig
    assert "unknown task" in client.command(action="start", task="no_such_task")
    assert "accepts the instructions" in client.command(action="start", task="block_bowl", instruction="juggle")
    assert sim.episode is None
    stopped = client.command(action="stop")
    assert stopped.kind == "stopped" and stopped.detail.get("idle")


def test_stop_ends_the_episode(rig) -> None:
    sim, policy, client = rig
    client.command(action="start", task="scattered_blocks", seed=1, max_steps=100_000)
    wait_until(lambda: policy.observations, message="the episode never asked the policy")  # it runs
    ev = client.command(action="stop")
    assert ev.kind == "stopped" and sim.episode is None


@pytest.mark.parametrize("error", [RenderError("no GL context (test)"), RuntimeError("a bug (test)")])
def test_an_episode_that_cannot_start_gets_a_typed_error_reply(rig, monkeypatch, error) -> None:
    """The found defect: a scene that failed to build (FatalError in the renderer) left the caller
    waiting with no events; every failure is now an error reply `<ErrorType>: <text>`."""
    sim, policy, client = rig

    def broken(*args, **kwargs):
        raise error

    monkeypatch.setattr("tokensteer_sim.service.SimEnv", broken)
    reply = client.command(action="start", task="block_bowl", seed=0)
    assert reply == f"{type(error).__name__}: {error}" and sim.episode is None
    assert not client.events


@pytest.mark.parametrize("rig", [(constant_chunk(0.3), {}, {"action_dim": 7})], indirect=True)
def test_policy_with_another_action_space_is_refused(rig) -> None:
    sim, policy, client = rig
    reply = client.command(action="start", task="block_bowl", seed=0)
    assert isinstance(reply, str) and "SpecMismatchError" in reply and sim.episode is None


@pytest.mark.parametrize("rig", [(constant_chunk(0.3), {"width": None, "height": None},
                                  {"image_size": (40, 48), "execute_steps": 4})], indirect=True)
def test_cameras_and_open_loop_steps_follow_the_policy_spec(rig) -> None:
    sim, policy, client = rig
    started = client.command(action="start", task="block_bowl", seed=0, max_steps=12)
    assert {k: started.detail[k] for k in ("width", "height", "execute_steps")} == {"width": 48, "height": 40, "execute_steps": 4}
    client.wait_for("timeout")
    assert [o.step for o in policy.observations] == [0, 4, 8]
    assert policy.observations[0].exterior_image.shape == (40, 48, 3)


@pytest.mark.parametrize("rig", [(constant_chunk(0.3), {"execute_steps": 5}, {"image_size": (40, 48), "execute_steps": 4})],
                         indirect=True)
def test_explicit_sim_settings_win_over_the_policy_spec(rig) -> None:
    sim, policy, client = rig
    started = client.command(action="start", task="block_bowl", seed=0, max_steps=10)
    assert {k: started.detail[k] for k in ("width", "height", "execute_steps")} == {"width": 32, "height": 32, "execute_steps": 5}
    client.wait_for("timeout")
    assert [o.step for o in policy.observations] == [0, 5]
    assert policy.observations[0].wrist_image.shape == (32, 32, 3)


@pytest.mark.parametrize("rig", [(constant_chunk(0.3), {"width": None, "height": None, "execute_steps": None})], indirect=True)
def test_without_a_spec_the_sim_uses_its_defaults(rig) -> None:
    sim, policy, client = rig
    started = client.command(action="start", task="block_bowl", seed=0, max_steps=1)
    assert {k: started.detail[k] for k in ("width", "height", "execute_steps")} == {"width": 224, "height": 224, "execute_steps": 8}


def test_success_event_carries_the_task_facts() -> None:
    """An expert-driven policy (it reads the sim's physics in-process) ends the episode with success."""
    ns = f"simexp{int(time.time() * 1000) % 10**8}"
    sim = SimService(SimSettings(namespace=ns, width=32, height=32, real_time=False, execute_steps=1,
                                 zenoh=ZenohSettings(listen=["tcp/127.0.0.1:0"])))
    with sim:
        loc = sim.listen_locators()
        state = {}

        def expert_chunk(obs):
            if obs.step == 0:
                state["expert"] = sim.env.expert(direction="left")
            return np.tile(state["expert"].act(sim.env.physics), (10, 1))

        with FakePolicy(ServiceSettings(namespace=ns, zenoh=ZenohSettings(connect=loc)), expert_chunk):
            client = Client(sim.keys, loc)
            wait_until_seen(sim, "policy")
            client.command(action="start", task="block_bowl", seed=2, max_steps=300)
            ev = client.wait_for("success", timeout=40)
            client.close()
    assert ev.detail["picked_direction"] == "left" and ev.detail["success"] and ev.detail["progress"] == 1.0
    assert 0.0 < ev.detail["path_efficiency"] < 1.0 and ev.detail["path_length"] > 0.2


def test_reset_puts_the_scene_back_without_running(rig) -> None:
    sim, policy, client = rig
    ev = client.command(action="reset", task="language_blocks", seed=3)
    assert ev.kind == "stopped" and ev.detail["reset"] and ev.instruction in sim.env.task.instructions
    assert client.command(action="reset").task == "language_blocks"  # same task when none is named
    # the sim handles its commands and steps on one thread: by this second reply a running episode
    # would have asked the policy for a chunk
    assert sim.episode is None and not policy.observations and not sim.counters.snapshot().get("queries")


class _Follower(Service):
    """Stands in for a clock follower: answers the sim's clock syncs, noting the order they come in."""

    def __init__(self, name: str, settings: ServiceSettings, log: list) -> None:
        self.name = name
        super().__init__(settings)
        self.calls = log

    def setup(self) -> None:
        self.serve(self.keys.clock_sync(self.name), SimTime, self.on_sync)

    def on_sync(self, request: SimTime) -> SimTime:
        self.calls.append((self.name, request.time, request.step))
        return self.message(SimTime, time=request.time, step=request.step, episode_id=request.episode_id)


def _slow_chunk(obs):
    time.sleep(0.6)  # past chunk_timeout_s: without lockstep the arm would hold
    return constant_chunk(0.3)(obs)


@pytest.mark.parametrize("rig", [(_slow_chunk, {"lockstep": True})], indirect=True)
def test_lockstep_waits_for_the_policy_and_syncs_followers_in_order(rig) -> None:
    sim, policy, client = rig
    calls: list = []
    loc = sim.listen_locators()
    followers = [_Follower(n, ServiceSettings(namespace=sim.keys.namespace, zenoh=ZenohSettings(connect=loc)), calls)
                 for n in ("kinematics", "intent")]
    with followers[0], followers[1]:
        wait_until_seen(sim, "intent")
        wait_until_seen(sim, "kinematics")
        client.command(action="start", task="block_bowl", seed=0, max_steps=10)
        end = client.wait_for("timeout")
        wait_until(lambda: len(calls) >= 22, message=lambda: f"{len(calls)} clock syncs")  # the last step's follow its end event
    assert end.detail["holds"] == 0 and not [e for e in client.events if e.kind == "hold"]
    assert [o.step for o in policy.observations] == [0, 8]
    base = calls[0][1]
    assert base == int(base) >= 1  # an episode starts on a whole second of sim time
    # every step (and the start) syncs intent then kinematics, at base + step / 15
    expected = [(n, base + k / 15.0, k) for k in range(11) for n in ("intent", "kinematics")]
    assert [(n, round(t, 9), k) for n, t, k in calls] == [(n, round(t, 9), k) for n, t, k in expected]
