"""A bad network between every service and the router: delay with jitter, loss, a blackhole.

The deployment of the fault suite (scripted user pressing left 1.5 s, resting 0.5 s; the
embedded policy; the sim at 15 Hz wall clock) with every service connected through
`tokensteer.impair`, a relay in front of the router, so that each message crosses the bad link
twice (sender -> router -> receiver), as `tc netem` on a namespace's loopback would make it. The
kernels of this project's machines have no `sch_netem` (`tc qdisc add dev lo root netem` answers
"Specified qdisc kind is unknown"), so the userspace relay is the substitute; its module docstring
says how it models loss and the blackhole. This test's own observer session connects to the
router directly and sees every message once it has crossed the link.

Conditions in turn, one observation window each (TOKENSTEER_NETWORK_WINDOW_S, 6 s by default; the table in docs/faults.md used 10):
clean, delay 20 ms ± 5, the same with 5 % loss, then a 2 s blackhole. Asserted: nothing moves
that was not asked for (every steered step steers left, the only direction pressed; no invalid
chunk executed; through the blackhole, once the last chunk that got across and its deadline are
spent, the arm holds until the link is back) and steering comes back after it. Reported, not
asserted (a shared machine): holds, held steps, late chunks, key -> first steered action p50/p95.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator

import numpy as np
import pytest

from tokensteer_policy.settings import EMBEDDED_EXECUTE_STEPS
from tokensteer_proto import robot
from tokensteer_proto.messages import RobotState

from .conftest import WAIT_S, Deployment, ImpairedLink, Measurements, _deployment, key_to_action_ms, p50_p95

pytestmark = pytest.mark.e2e  # starts processes over a real Zenoh router (the quick tier skips it)

CHUNK_TIMEOUT_S = 1.0
"""The sim's chunk deadline here: the service's 0.5 s plus room for four crossings of a 20 ms link
and a decode on a shared 2-core machine."""
EXECUTE_S = EMBEDDED_EXECUTE_STEPS / robot.CONTROL_HZ
"""What one chunk drives before the next is due (the embedded policy's execute 4 at 15 Hz)."""
WINDOW_S = float(os.environ.get("TOKENSTEER_NETWORK_WINDOW_S", 6.0))
BLACKHOLE_S = 2.0
CONDITIONS = [("clean", ["clear"]), ("delay 20 ms ± 5", ["delay 20 5"]), ("delay 20 ms ± 5, 5 % loss", ["loss 0.05"]),
              (f"{BLACKHOLE_S:.0f} s blackhole", ["clear", f"blackhole {BLACKHOLE_S}"])]


@pytest.fixture(scope="module")
def link() -> Iterator[ImpairedLink]:
    relay = ImpairedLink()
    yield relay
    relay.close()


@pytest.fixture(scope="module")
def impaired(tmp_path_factory, link: ImpairedLink) -> Iterator[Deployment]:
    yield from _deployment(tmp_path_factory.mktemp("state-net"), link=link, chunk_timeout_s=CHUNK_TIMEOUT_S)


def _held_runs(states: list[RobotState]) -> int:
    """How many times the arm went from moving to holding."""
    return sum(1 for a, b in zip(states, states[1:]) if b.holding and not a.holding)


def test_a_bad_link_holds_the_arm_moves_nothing_unasked_and_steering_comes_back(impaired: Deployment, link: ImpairedLink,
                                                                                measured: Measurements) -> None:
    d = impaired
    episode = d.start_episode(seed=41).episode_id
    windows: list[tuple[str, float, float, dict]] = []
    for name, commands in CONDITIONS:
        start = time.time()
        for command in commands:
            reply = link.set(command)
        end = start + WINDOW_S
        while time.time() < end:  # the observation window; an episode the policy finished is followed by the next
            time.sleep(0.2)
            if any(e.episode_id == episode and e.kind in ("success", "timeout", "stopped") for e in d.events.since(start)):
                episode = d.command(action="start", task="block_bowl", seed=42 + len(windows), max_steps=100_000).episode_id
        windows.append((name, start, end, reply["stats"]))
    link.set("clear")
    back = windows[-1][1] + BLACKHOLE_S
    # steering comes back after the blackhole; the sim's later steps arriving also means everything
    # stamped before them has crossed the (in-order) link
    d.wait_for(lambda: any(s.stamp > back and s.steered for s in d.states.since(0)), WAIT_S, "steering never came back")
    final = link.set("stats")["stats"]

    states = sorted((s for s in d.states.since(0) if s.stamp >= windows[0][1]), key=lambda s: s.stamp)
    assert states, "no robot state crossed the link"
    assert not [s for s in states if s.steered and s.direction != "left"], "steered in a direction nobody pressed"
    bh_start = windows[-1][1]
    must_hold = [s for s in states if bh_start + EXECUTE_S + CHUNK_TIMEOUT_S + 0.2 <= s.stamp <= bh_start + BLACKHOLE_S]
    assert all(s.holding for s in must_hold), "the arm moved while no chunk could cross the link"
    latencies = key_to_action_ms(d.intents.since(0), states)
    t_end = windows[-1][2]
    assert d.counters("sim", t_end).get("invalid_chunks", 0) == d.counters("sim", windows[0][1]).get("invalid_chunks", 0)

    for i, (name, start, end, stats) in enumerate(windows):
        inside = [s for s in states if start <= s.stamp < end]
        lat = [ms for at, ms in latencies if start <= at < end]
        relayed = (windows[i + 1][3] if i + 1 < len(windows) else final)
        measured.add(f"bad network: {name}", "nothing unasked moves; holds when chunks are late; steering back after",
                     steps=len(inside), held_steps=sum(s.holding for s in inside), holds=_held_runs(inside),
                     late_chunks=d.counters("sim", end).get("stale_chunks", 0) - d.counters("sim", start).get("stale_chunks", 0),
                     steered_steps=sum(s.steered for s in inside),
                     unasked_steered_steps=sum(s.steered and s.direction != "left" for s in inside),
                     presses=len(lat), presses_never_acted=sum(x is None for x in lat),
                     key_to_action_ms_p50_p95=p50_p95(np.array([x for x in lat if x is not None])),
                     relay_chunks=relayed["chunks"] - stats["chunks"], relay_lost=relayed["lost"] - stats["lost"],
                     relay_held=relayed["held"] - stats["held"])
    assert latencies, "the scripted user never pressed"
