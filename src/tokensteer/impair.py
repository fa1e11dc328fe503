"""A TCP relay that makes the link it carries a bad one: delay with jitter, loss, a blackhole.

    python -m tokensteer.impair LISTEN_PORT UPSTREAM_PORT      (both on 127.0.0.1)

then, one command a line on stdin, each answered by one JSON line on stdout:

    delay 20 5        every chunk of bytes waits 20 ms ± 5 (normal, clipped at 0), each direction
    loss 0.05         5 % of chunks are "lost": delivered only after TCP's retransmission timeout
    blackhole 2       nothing gets through for 2 s, then what was sent arrives as TCP would deliver it
    clear             a clean link again
    stats             what was relayed

It stands in for `tc qdisc ... netem` where the kernel has no `sch_netem` (this project's CI
machines): put it between the services and the Zenoh router (`Launcher(..., services_connect=[relay])`)
and every message of the deployment crosses it twice, as netem on a namespace's loopback would
make it. TCP hides loss from the application, so a lost segment is modelled by what it costs the
receiver: the data arrives after one retransmission timeout (Linux's minimum RTO, 200 ms), and
later data waits behind it (TCP delivers in order). A blackhole of D seconds holds everything sent
in it until the first retransmission after it ends (RTO doubling from 200 ms), as a real outage
of D seconds does; a Zenoh session whose lease runs out in it is closed and reconnects.
Bytes are never altered, dropped or reordered.
"""

from __future__ import annotations

import asyncio
import json
import random
import sys
from dataclasses import asdict, dataclass

RTO_S = 0.2
"""Linux's minimum TCP retransmission timeout: what a lost segment costs on a short path."""
CHUNK_BYTES = 65536


@dataclass
class Conditions:
    """The link's state now; the relay reads it once per chunk."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    blackhole_until: float = 0.0
    """Loop time before which nothing gets through."""

    def due(self, now: float, rng: random.Random) -> tuple[float, bool]:
        """When a chunk read at `now` reaches the other side (before the in-order rule), and
        whether it was lost once on the way."""
        at = now + max(0.0, rng.gauss(self.delay_s, self.jitter_s) if self.jitter_s else self.delay_s)
        lost = bool(self.loss) and rng.random() < self.loss
        if lost:
            at += RTO_S
        if now < self.blackhole_until:  # retransmitted at now + 0.2, + 0.4, + 0.8, ... until one gets through
            retry, rto = now + RTO_S, RTO_S
            while retry < self.blackhole_until:
                rto *= 2
                retry += rto
            at = max(at, retry + self.delay_s)
        return at, lost


@dataclass
class Stats:
    connections: int = 0
    chunks: int = 0
    bytes: int = 0
    lost: int = 0
    """Chunks that paid a retransmission timeout."""
    held: int = 0
    """Chunks that arrived in a blackhole."""


class Relay:
    """Accepts on 127.0.0.1:`listen_port`, opens 127.0.0.1:`upstream_port` for each connection and
    relays both directions under the same conditions."""

    def __init__(self, listen_port: int, upstream_port: int, seed: int = 0) -> None:
        self.listen_port, self.upstream_port = listen_port, upstream_port
        self.conditions = Conditions()
        self.stats = Stats()
        self._rng = random.Random(seed)

    async def serve(self) -> asyncio.Server:
        return await asyncio.start_server(self._connection, "127.0.0.1", self.listen_port)

    async def _connection(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            writer.close()
            return
        self.stats.connections += 1
        await asyncio.gather(self._pump(reader, up_writer), self._pump(up_reader, writer), return_exceptions=True)

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[float, bytes | None]] = asyncio.Queue()

        async def deliver() -> None:
            while True:
                due, data = await queue.get()
                if data is None:
                    return
                await asyncio.sleep(max(0.0, due - loop.time()))
                writer.write(data)
                await writer.drain()

        sender = asyncio.create_task(deliver())
        last_due = 0.0
        try:
            while data := await reader.read(CHUNK_BYTES):
                now, c = loop.time(), self.conditions
                due, lost = c.due(now, self._rng)
                self.stats.chunks += 1
                self.stats.bytes += len(data)
                self.stats.lost += lost
                self.stats.held += now < c.blackhole_until
                last_due = max(due, last_due)  # in order, as TCP delivers
                queue.put_nowait((last_due, data))
        except (ConnectionError, OSError):
            pass
        finally:
            queue.put_nowait((0.0, None))
            try:
                await sender
            except (ConnectionError, OSError):
                pass
            writer.close()

    def command(self, line: str, now: float) -> dict:
        """Apply one control line (module docstring); returns the state or an `error`."""
        words = line.split()
        try:
            if words[:1] == ["delay"] and len(words) in (2, 3):
                self.conditions.delay_s = float(words[1]) / 1000
                self.conditions.jitter_s = float(words[2]) / 1000 if len(words) == 3 else 0.0
            elif words[:1] == ["loss"] and len(words) == 2 and 0.0 <= float(words[1]) <= 1.0:
                self.conditions.loss = float(words[1])
            elif words[:1] == ["blackhole"] and len(words) == 2 and float(words[1]) >= 0:
                self.conditions.blackhole_until = now + float(words[1])
            elif words == ["clear"]:
                self.conditions = Conditions()
            elif words != ["stats"]:
                return {"error": f"unknown command {line.strip()!r}"}
        except ValueError:
            return {"error": f"bad number in {line.strip()!r}"}
        conditions = asdict(self.conditions)
        # the loop's clock means nothing outside the relay: the blackhole's time left instead
        conditions["blackhole_for_s"] = max(0.0, conditions.pop("blackhole_until") - now)
        return {"ok": True, "conditions": conditions, "stats": asdict(self.stats)}


async def _main(listen_port: int, upstream_port: int) -> None:
    relay = Relay(listen_port, upstream_port)
    server = await relay.serve()
    loop = asyncio.get_running_loop()
    print(json.dumps({"listening": f"tcp/127.0.0.1:{server.sockets[0].getsockname()[1]}"}), flush=True)
    reader = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    while line := await reader.readline():  # stdin closed: the relay ends
        print(json.dumps(relay.command(line.decode(), loop.time())), flush=True)
    server.close()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2 or not all(a.isdigit() for a in args):
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    asyncio.run(_main(int(args[0]), int(args[1])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
