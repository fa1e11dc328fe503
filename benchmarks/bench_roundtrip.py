"""Round trip of one message between two service processes through a local router.

    uv run python benchmarks/bench_roundtrip.py [--n 2000]

Process A publishes a DirectionIntent; process B (a real `Service`) decodes, validates and
republishes it; A decodes the echo. Also times a query/reply (Observation -> ActionChunk-sized
reply is left to the policy benchmarks; here a bodiless PolicySpec query). Prints median and p99.
"""

from __future__ import annotations

import argparse
import queue
import subprocess
import sys
import time

import numpy as np
import zenoh

from tokensteer.client import fetch_spec
from tokensteer_proto import codec
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import DirectionIntent, NormStats, PolicySpec
from tokensteer_proto.runtime import Service
from tokensteer_proto.settings import ServiceSettings, ZenohSettings
from tokensteer_proto.testing import RouterProcess, service_env, unique_namespace, wait_alive


class Pong(Service):
    name = "pong"

    def setup(self) -> None:
        out = Keys(self.keys.namespace + "-out")
        self.subscribe(self.keys.intent_direction, DirectionIntent, lambda m: self.publish(out.intent_direction, m), fifo=True)
        spec = self.message(PolicySpec, spec_version="bench", horizon=10, action_dim=8, normalization="quantile",
                            stats=NormStats(q01=-np.ones(8), q99=np.ones(8)), tokenizer_files={"t.json": b"{}"})
        self.serve(self.keys.policy_spec, None, lambda: spec)


def _stats(name: str, samples_s: list[float]) -> str:
    us = np.array(samples_s) * 1e6
    return f"{name}: n={len(us)} median={np.median(us):.0f} us p99={np.percentile(us, 99):.0f} us"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=2000)
    parser.add_argument("--pong", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.pong:
        sys.exit(Pong(ServiceSettings()).run())
    namespace = unique_namespace("bench")
    with RouterProcess() as router:
        child = subprocess.Popen([sys.executable, __file__, "--pong"], env=service_env(router, namespace, "pong-1"), stderr=subprocess.DEVNULL)
        try:
            with zenoh.open(ZenohSettings(mode="client", connect=router).to_config()) as session:
                keys, out = Keys(namespace), Keys(namespace + "-out")
                wait_alive(session, keys.alive("pong"))
                echoes: queue.Queue[bytes] = queue.Queue()
                session.declare_subscriber(out.intent_direction, lambda s: echoes.put(s.payload.to_bytes()))
                time.sleep(0.5)
                pub = session.declare_publisher(keys.intent_direction)
                rtt = []
                for i in range(args.n + 100):
                    msg = DirectionIntent.now("bench", i, active=True, source="bench", direction="left", vector=np.array([0.0, 1.0, 0.0]), magnitude=0.5)
                    t0 = time.perf_counter()
                    pub.put(codec.encode(msg))
                    codec.decode(echoes.get(timeout=5), DirectionIntent)
                    if i >= 100:  # warm-up
                        rtt.append(time.perf_counter() - t0)
                query = []
                for i in range(args.n // 4 + 20):
                    t0 = time.perf_counter()
                    fetch_spec(session, keys, timeout_s=5.0)
                    if i >= 20:
                        query.append(time.perf_counter() - t0)
                print(f"payload {len(codec.encode(msg))} B, 2 processes via a local router (client mode)")
                print(_stats("pub/sub round trip (encode+decode+validate both ways)", rtt))
                print(_stats("query/reply PolicySpec", query))
        finally:
            child.terminate()
            child.wait(timeout=10)


if __name__ == "__main__":
    main()
