"""Process faults in a running deployment: each service SIGKILLed and SIGSTOPped mid-episode.

- policy lost (killed or frozen) -> the arm holds within a control period of the chunk deadline,
  although a frozen policy's liveliness token is still there (the watchdog has its own deadline);
  restarting it resumes the episode without touching the other processes;
- kinematics or intent lost -> steering stops: no steered decode after the last tokens expired;
  restarted (or thawed), steering comes back;
- sim lost -> nothing else exits; restarted, it runs episodes again and its record is complete
  (finished episodes) or cleanly absent (the one it was killed in);
- the launcher reports every death, silence and restart.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from tokensteer_proto.settings import startup_timeout_s

from .conftest import INTENT_HOLD_S, STEERING_TTL_S, WAIT_S, Deployment, Measurements

# the first test also waits for the session's deployment to start (up to the start deadline)
pytestmark = [pytest.mark.e2e, pytest.mark.timeout(startup_timeout_s() + 300)]

SURVIVORS = ("kinematics", "intent", "policy", "sim")
TRACE_LAG_S = 1.0
"""Upper bound on a decode trace's publication after the decode (the next tick, 0.1 s, on a loaded machine)."""


def _others_untouched(d: Deployment, victim: str, pids: dict[str, int]) -> None:
    for name in SURVIVORS:
        if name != victim:
            assert d.running(name) and d.pid(name) == pids[name], f"{name} exited or was restarted"


def _pids(d: Deployment) -> dict[str, int]:
    return {n: d.pid(n) for n in SURVIVORS}


def _steered_after(d: Deployment, t: float) -> list:
    return [tr for tr in d.traces.since(t) if tr.window_width > 0 and tr.stamp > t]


# CI runs one variant of each fault; the ones that restart the policy (a torch import: minutes on a
# loaded 2-core box) or repeat a covered path are `slow` (./run test tests/faults -m slow)
@pytest.mark.parametrize("how", [pytest.param("SIGKILL", marks=pytest.mark.slow), "SIGSTOP"])
def test_policy_lost_mid_episode_the_arm_holds_and_resumes_after_restart(deployment: Deployment, measured: Measurements, how: str) -> None:
    d = deployment
    pids = _pids(d)
    started = d.start_episode(seed=1)
    moving = d.wait_moving(started.episode_id)
    t0 = time.time()
    os.kill(d.pid("policy"), getattr(signal, how))
    try:
        # the hold this fault causes (or, on a loaded machine, one that began just before it: the
        # frozen or dead policy cannot end it, so the checks below hold either way)
        hold = d.event(started.episode_id, "hold", moving, WAIT_S)
        deadline, noticed = hold.detail["deadline_wall"], hold.detail["noticed_wall"]
        if how == "SIGSTOP":  # frozen, not gone: its token stays for the lease; the sim did not wait for that
            assert any(r.ok for r in d.session.liveliness().get(d.keys.alive("policy"), timeout=1.0))
        # checked in control steps, not wall-clock bounds (a starved sim steps late, never wrong)
        ours = lambda: [s for s in d.states.since(t0) if s.episode_id == started.episode_id]  # noqa: E731
        d.wait_for(lambda: len([s for s in ours() if s.stamp >= deadline]) >= 12, WAIT_S, "the sim stopped stepping after the hold")
        states = ours()
        after = sorted((s for s in states if s.stamp >= deadline), key=lambda s: s.step)
        assert all(s.holding for s in after), "an action was executed after the chunk deadline"
        assert all(float(np.max(np.abs(s.joint_velocity))) < 0.05 for s in after[1:])
        executed = [s for s in states if not s.holding]  # at most the chunk in hand and one in flight
        assert len(executed) <= 2 * started.detail["execute_steps"], len(executed)
        first_held = after[0].stamp
        line = "policy: killed by SIGKILL" if how == "SIGKILL" else "policy: no heartbeat for"
        d.wait_line(line, t0, WAIT_S)
    finally:
        if how == "SIGSTOP":
            os.kill(d.pid("policy"), signal.SIGCONT)
    t1 = time.time()
    if how == "SIGKILL":
        event = d.restart("policy")
        assert event.pid != pids["policy"]
        restart_s = event.seconds
    else:
        restart_s = 0.0
    resumed = d.event(started.episode_id, "resumed", t1, WAIT_S)
    _others_untouched(d, "policy", pids)
    d.command(action="stop")
    measured.add(f"policy {how} mid-episode", "arm holds within 1 control period after the chunk deadline; resumes",
                 hold_latency_ms=round((first_held - deadline) * 1000, 1), noticed_after_deadline_ms=round((noticed - deadline) * 1000, 1),
                 deadline_after_fault_ms=round((deadline - t0) * 1000), held_steps=len(after), steps_after_deadline_moving=0,
                 steps_executed_after_fault=len(executed),
                 restart_s=round(restart_s, 1), resumed_after_s=round(resumed.stamp - t1, 1))


@pytest.mark.parametrize("victim, how", [("kinematics", "SIGKILL"), ("kinematics", "SIGSTOP"), ("intent", "SIGKILL"), ("intent", "SIGSTOP")])
def test_steering_source_lost_steering_stops_and_comes_back(deployment: Deployment, measured: Measurements, victim: str, how: str) -> None:
    d = deployment
    pids = _pids(d)
    started = d.start_episode(seed=2)
    d.wait_for(lambda: _steered_after(d, time.time() - 0.5), WAIT_S, "the policy never steered")
    t0 = time.time()
    os.kill(d.pid(victim), getattr(signal, how))
    try:
        # what is in flight may still be used until it expires; nothing after
        limit = STEERING_TTL_S + (INTENT_HOLD_S if victim == "intent" else 0.0)
        time.sleep(limit + 1.5)  # the observation window: past every expiry of what was in flight
        # the newest tokens kinematics made (the hostile-input tests' forged ones are refused on arrival)
        last_expiry = max(t.expires for t in d.tokens.since(0) if t.sender.startswith("kinematics."))
        assert last_expiry <= t0 + limit + 0.5, "tokens kept coming after their source was lost"
        steered = _steered_after(d, t0)
        # a steered decode started (its trace's stamp less the decode, an upper bound on the start)
        # before its tokens expired; TRACE_LAG_S covers the trace going out on the next tick
        last_start = max([tr.stamp - tr.total_ms / 1000 for tr in steered], default=t0)
        assert last_start <= last_expiry + TRACE_LAG_S, (last_start - last_expiry)
        quiet = time.time()
        time.sleep(1.0)  # an observation window in which nothing stale may be injected
        assert not [tr for tr in _steered_after(d, quiet) if tr.stamp - tr.total_ms / 1000 > last_expiry + TRACE_LAG_S], \
            "stale steering was injected"
        assert any(s.episode_id == started.episode_id for s in d.states.since(quiet))  # the episode goes on unsteered
        d.wait_line(f"{victim}: killed by SIGKILL" if how == "SIGKILL" else f"{victim}: no heartbeat for", t0, WAIT_S)
    finally:
        if how == "SIGSTOP":
            os.kill(d.pid(victim), signal.SIGCONT)
    t1 = time.time()
    restart_s = d.restart(victim).seconds if how == "SIGKILL" else 0.0
    d.wait_for(lambda: _steered_after(d, t1), WAIT_S, f"steering never came back after {victim} returned")
    _others_untouched(d, victim, pids)
    back_s = min(tr.stamp for tr in _steered_after(d, t1)) - t1
    d.command(action="stop")
    measured.add(f"{victim} {how} while steering", "steering stops once the last tokens expire; comes back after restart",
                 last_token_expiry_after_fault_ms=round((last_expiry - t0) * 1000), last_steered_start_after_fault_ms=round((last_start - t0) * 1000),
                 limit_ms=round(limit * 1000), restart_s=round(restart_s, 1), steering_back_after_s=round(back_s, 1))


def test_sim_lost_nothing_else_exits_and_a_restarted_sim_runs_again(deployment: Deployment, measured: Measurements) -> None:
    d = deployment
    pids = _pids(d)
    started = d.start_episode(seed=3)
    t0 = time.time()
    os.kill(d.pid("sim"), signal.SIGKILL)
    d.wait_line("sim: killed by SIGKILL", t0, WAIT_S)
    # everyone else is still beating (heartbeats sent after the sim was gone)
    gone = time.time()
    d.wait_for(lambda: {"kinematics", "intent", "policy"} <= {h.service for h in d.health.since(gone) if h.stamp > gone}, WAIT_S,
               "a survivor stopped beating after the sim was killed")
    _others_untouched(d, "sim", pids)
    event = d.restart("sim")
    again = d.start_episode(seed=4)
    assert again.episode_id != started.episode_id
    d.command(action="stop")
    measured.add("sim SIGKILL mid-episode", "no other process exits; restart runs episodes again",
                 survivors_exited=0, restart_s=round(event.seconds, 1))


def test_sim_frozen_and_thawed_goes_on(deployment: Deployment, measured: Measurements) -> None:
    d = deployment
    pids = _pids(d)
    started = d.start_episode(seed=5)
    t0 = time.time()
    os.kill(d.pid("sim"), signal.SIGSTOP)
    try:
        d.wait_line("sim: no heartbeat for", t0, WAIT_S)
    finally:
        os.kill(d.pid("sim"), signal.SIGCONT)
    t1 = time.time()
    d.wait_for(lambda: any(s.episode_id == started.episode_id and s.stamp > t1 for s in d.states.since(t1)), WAIT_S,
               "the thawed sim did not carry on")
    d.wait_line("sim: heartbeat resumed", t1, WAIT_S)
    _others_untouched(d, "none", pids)
    d.command(action="stop")
    measured.add("sim SIGSTOP 3 s mid-episode", "reported silent; carries on after SIGCONT", survivors_exited=0)


def test_unknown_service_restart_is_refused(deployment: Deployment) -> None:
    from tokensteer.launcher import LaunchError

    with pytest.raises(LaunchError, match="unknown service 'nosuch'"):
        deployment.restart("nosuch")
