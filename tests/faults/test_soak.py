"""Load and soak: the whole loop at 15 Hz with intents at 50 Hz, measured.

The CI variant runs 30 s of wall clock (the sim has no faster-than-real-time clock in the full
loop yet); the long one is `slow`: `TOKENSTEER_SOAK_S=1800 ./run test tests/faults/test_soak.py -m slow -s`
(30 min by default), with a person-like user (`PERSON_SCRIPT`: bursts, releases, direction
changes) instead of the suite's left-and-rest, and key -> first steered action (from the intent
service's DirectionIntent) per 5-minute window. Both report RSS drift per service, the control loop's period jitter (from
the sim's RobotState stamps, one per control step), late and invalid chunks, holds, and every
service's counters over the run. Asserted: nobody exits, the loop keeps running and steering;
the numbers go to the report (timings are not asserted on a shared machine).
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator

import numpy as np
import pytest

from tokensteer_proto.settings import startup_timeout_s

from .conftest import PERIOD, PERSON_SCRIPT, Deployment, Measurements, _deployment, key_to_action_ms, p50_p95
from .test_hostile_input import _rss_kib

pytestmark = pytest.mark.e2e  # starts processes over a real Zenoh router (the quick tier skips it)

SERVICES = ("kinematics", "intent", "policy", "sim")
LONG_S = int(os.environ.get("TOKENSTEER_SOAK_S", 1800))
WINDOW_S = 300.0
"""The long soak's report is per window of this length (the CI one's: thirds of its 30 s)."""


def _periods(stamps: np.ndarray) -> np.ndarray:
    """Seconds between consecutive control steps, not across an episode restart."""
    gaps = np.diff(stamps)
    return gaps[gaps < 2.0]


def _delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: v - before.get(k, 0) for k, v in sorted(after.items()) if v - before.get(k, 0)}


@pytest.fixture(scope="module")
def person_deployment(tmp_path_factory) -> Iterator[Deployment]:
    """The suite's deployment with a person-like user at the keys (`PERSON_SCRIPT`)."""
    yield from _deployment(tmp_path_factory.mktemp("state-person"), script=PERSON_SCRIPT)


@pytest.mark.parametrize(("seconds", "kill_router"), [
    pytest.param(30, False, id="ci", marks=[pytest.mark.timeout(startup_timeout_s() + 300)]),
    pytest.param(LONG_S, True, marks=[pytest.mark.slow, pytest.mark.timeout(LONG_S + startup_timeout_s() + 600)], id="long")])
def test_soak_full_loop(request, measured: Measurements, seconds: int, kill_router: bool) -> None:
    """The long soak has a person-like user (bursts, releases, direction changes) and kills the
    router half-way (SIGKILL from outside): the launcher restarts it on the same port, every session
    reconnects, and the loop must run and steer again. Key -> first steered action is reported per window."""
    d: Deployment = request.getfixturevalue("person_deployment" if kill_router else "deployment")
    pids = {s: d.pid(s) for s in SERVICES}
    t0 = time.time()
    before = {s: d.counters(s, t0) for s in SERVICES}
    rss0 = {s: _rss_kib(pids[s])[0] for s in SERVICES}
    started = d.command(action="start", task="block_bowl", seed=31, max_steps=100_000)
    episodes = [started.episode_id]
    samples: list[tuple[float, dict[str, int]]] = []
    window = min(WINDOW_S, seconds / 3)
    edges = [t0 + window * (i + 1) for i in range(int(seconds // window))]
    sim_at = [before["sim"]]  # the sim's counters at each window's end (holds, late chunks)
    end = t0 + seconds
    kill_at, killed_at, restarted_at = (t0 + seconds / 2 if kill_router else None), None, 0.0
    while time.time() < end:
        next_kill = kill_at if kill_at is not None and killed_at is None else end
        time.sleep(min(10.0, max(0.0, end - time.time()), max(0.0, next_kill - time.time())))
        if kill_at is not None and killed_at is None and time.time() >= kill_at:
            killed_at = time.time()
            os.kill(d.pid("router"), signal.SIGKILL)
            restarted_at = d.wait_line("router: restarted", killed_at, timeout_s=120)
        samples.append((time.time() - t0, {s: _rss_kib(pids[s])[0] for s in SERVICES}))
        while len(sim_at) <= len(edges) and time.time() >= edges[len(sim_at) - 1]:
            sim_at.append(d.counters("sim", edges[len(sim_at) - 1]))
        ended = [e for e in d.events.since(t0) if e.episode_id == episodes[-1] and e.kind in ("success", "timeout", "stopped")]
        if ended:  # an episode that succeeded: start the next one
            episodes.append(d.command(action="start", task="block_bowl", seed=31 + len(episodes), max_steps=100_000).episode_id)
    d.command(action="stop")
    t1 = time.time()
    after = {s: d.counters(s, t1) for s in SERVICES}  # each service's first heartbeat after the soak
    for s in SERVICES:
        assert d.running(s) and d.pid(s) == pids[s], f"{s} exited during the soak"
    states = sorted((m for m in d.states.since(t0) if m.episode_id in episodes and m.stamp <= t1), key=lambda m: (m.stamp))
    stamps = np.array([m.stamp for m in states])
    gaps = _periods(stamps)
    steered = [tr for tr in d.traces.since(t0) if tr.window_width > 0]
    # the loop keeps running: at least one step a second (15 on an idle machine; this is a check for a
    # stall, the rates go to the report)
    assert len(states) >= seconds, f"the loop stalled: {len(states)} steps in {seconds} s"
    assert steered, "no steering during the soak"
    jitter = np.abs(gaps - PERIOD) * 1000
    recovery = None
    if killed_at is not None:
        later = [m for m in states if m.stamp > killed_at]
        hold = next((i for i, m in enumerate(later) if m.holding), None)  # the chunks it lost
        resumed = next((m.stamp for m in later[hold or 0:] if not m.holding), None)
        assert resumed is not None, "the loop never executed a chunk again after the router restart"
        assert any(tr.stamp > killed_at for tr in steered), "no steering after the router restart"
        recovery = {"killed_at_s": round(killed_at - t0, 1),
                    "restarted_after_s": round(restarted_at - killed_at, 2),
                    "held_steps": sum(m.holding for m in later if m.stamp <= resumed),
                    "moving_again_after_s": round(resumed - killed_at, 2)}
    sim = _delta(after["sim"], before["sim"])
    rss1 = {s: _rss_kib(pids[s])[0] for s in SERVICES}
    hours = (t1 - t0) / 3600
    measured.add(f"soak {seconds} s: full loop at 15 Hz, intents at 50 Hz", "no exits; bounded RSS; loop on time",
                 control_steps=len(states), steps_expected=round(seconds / PERIOD),
                 period_ms_p50=round(float(np.percentile(gaps, 50)) * 1000, 1),
                 jitter_ms_p99=round(float(np.percentile(jitter, 99)), 1), jitter_ms_max=round(float(jitter.max()), 1),
                 chunks=sim.get("chunks", 0), late_chunks=sim.get("stale_chunks", 0), invalid_chunks=sim.get("invalid_chunks", 0),
                 holds=sim.get("holds", 0), steered_decodes=len(steered), episodes=len(episodes),
                 rss_mib={s: round(rss1[s] / 1024) for s in SERVICES},
                 rss_drift_mib={s: round((rss1[s] - rss0[s]) / 1024, 1) for s in SERVICES},
                 rss_drift_mib_per_h={s: round((rss1[s] - rss0[s]) / 1024 / hours, 1) for s in SERVICES},
                 counters={s: _delta(after[s], before[s]) for s in SERVICES},
                 router_restart=recovery,
                 windows=_windows(t0, window, states, d.traces.since(t0), sim_at, samples,
                                  key_to_action_ms([m for m in d.intents.since(t0) if m.stamp <= t1], states)))


def _windows(t0: float, window: float, states: list, traces: list, sim_at: list[dict[str, int]],
             samples: list[tuple[float, dict[str, int]]], latencies: list[tuple[float, float | None]]) -> list[dict[str, object]]:
    """The soak window by window: key -> first steered action, control period and decode time
    (p50/p95), steps, holds and late chunks, and each service's RSS at the window's end — a drift
    or a slowdown shows as a trend."""
    out = []
    for i in range(len(sim_at) - 1):
        a, b = t0 + i * window, t0 + (i + 1) * window
        stamps = np.array([m.stamp for m in states if a <= m.stamp < b])
        gaps = _periods(stamps) * 1000
        decode = np.array([tr.total_ms for tr in traces if a <= tr.stamp < b])
        pressed = [ms for at, ms in latencies if a <= at < b]
        acted = np.array([ms for ms in pressed if ms is not None])
        sim = _delta(sim_at[i + 1], sim_at[i])
        rss = [r for t, r in samples if t <= b - t0]
        out.append({"minutes": f"{i * window / 60:.1f}-{(i + 1) * window / 60:.1f}", "steps": int(stamps.size),
                    "presses": len(pressed), "presses_never_acted": len(pressed) - int(acted.size),
                    "key_to_action_ms_p50_p95": p50_p95(acted),
                    "period_ms_p50_p95": p50_p95(gaps), "decode_ms_p50_p95": p50_p95(decode),
                    "holds": sim.get("holds", 0), "late_chunks": sim.get("stale_chunks", 0),
                    "rss_mib": {s: round(v / 1024) for s, v in rss[-1].items()} if rss else None})
    return out
