"""tokensteer.impair: the relay that stands in for tc netem (tests/faults/test_bad_network.py)."""

from __future__ import annotations

import asyncio
import random
import subprocess
import sys
import json

from tokensteer.impair import RTO_S, Conditions, Relay
from tokensteer_proto.testing import free_port


def test_loss_costs_one_retransmission_timeout_and_a_blackhole_holds_until_the_retry_after_it():
    rng = random.Random(0)
    assert Conditions(delay_s=0.02).due(10.0, rng) == (10.02, False)
    lost = [Conditions(delay_s=0.02, loss=1.0).due(10.0, rng)]
    assert lost == [(10.02 + RTO_S, True)]
    jittered = [Conditions(delay_s=0.02, jitter_s=0.005).due(0.0, rng)[0] for _ in range(2000)]
    assert 0.019 < sum(jittered) / len(jittered) < 0.021 and min(jittered) >= 0.0
    # sent 0.5 s into a 2 s outage: retries at +0.2, +0.6, +1.4 (all inside), +3.0 gets through
    at, _ = Conditions(blackhole_until=2.0).due(0.5, rng)
    assert abs(at - 3.5) < 1e-9
    assert Conditions(blackhole_until=2.0).due(2.5, rng) == (2.5, False)  # after it: no effect


async def _through_relay(commands: list[str], payloads: list[bytes]) -> tuple[list[float], bytes, dict]:
    """Send `payloads` through a relay in front of an echo server; their round-trip times and what came back."""
    async def echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while data := await reader.read(65536):
            writer.write(data)
            await writer.drain()
        writer.close()

    loop = asyncio.get_running_loop()
    upstream = await asyncio.start_server(echo, "127.0.0.1", 0)
    relay = Relay(free_port(), upstream.sockets[0].getsockname()[1])
    server = await relay.serve()
    for c in commands:
        assert relay.command(c, loop.time()).get("ok"), c
    reader, writer = await asyncio.open_connection("127.0.0.1", relay.listen_port)
    times, back = [], b""
    for p in payloads:
        t0 = loop.time()
        writer.write(p)
        await writer.drain()
        got = await asyncio.wait_for(reader.readexactly(len(p)), 10)
        times.append(loop.time() - t0)
        back += got
    writer.close()
    server.close()
    upstream.close()
    return times, back, relay.command("stats", loop.time())["stats"]


def test_bytes_cross_intact_in_order_and_delayed_both_ways():
    payloads = [bytes([i]) * (1 + 97 * i) for i in range(20)]
    clean, back, _ = asyncio.run(_through_relay(["clear"], payloads))
    delayed, back_delayed, stats = asyncio.run(_through_relay(["delay 20 5"], payloads))
    assert back == back_delayed == b"".join(payloads)
    assert sorted(delayed)[len(delayed) // 2] > 0.030 > sorted(clean)[len(clean) // 2]  # twice 20 ms a round trip
    assert stats["chunks"] >= 40 and stats["connections"] == 1


def test_a_blackhole_delivers_nothing_until_it_ends():
    times, back, stats = asyncio.run(_through_relay(["blackhole 0.5"], [b"x" * 10]))
    assert back == b"x" * 10 and times[0] >= 0.5 and stats["held"] >= 1


def test_the_process_answers_every_command_and_refuses_bad_ones():
    proc = subprocess.Popen([sys.executable, "-m", "tokensteer.impair", str(free_port()), str(free_port())],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert json.loads(proc.stdout.readline())["listening"].startswith("tcp/127.0.0.1:")
        replies = []
        for line in ("delay 20 5", "loss 2", "loss 0.05", "jump", "blackhole -1", "stats"):
            proc.stdin.write(line + "\n")
            proc.stdin.flush()
            replies.append(json.loads(proc.stdout.readline()))
        assert [("error" in r) for r in replies] == [False, True, False, True, True, False]
        assert replies[-1]["conditions"]["delay_s"] == 0.02 and replies[-1]["conditions"]["loss"] == 0.05
    finally:
        proc.stdin.close()
        assert proc.wait(timeout=10) == 0
