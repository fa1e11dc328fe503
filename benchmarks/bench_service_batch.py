"""Time per chunk for each robot when 1, 4 or 16 robots share one policy service, batched or not.

    OMP_NUM_THREADS=1 uv run python benchmarks/bench_service_batch.py [--robots 1 4 16] [--chunks 4]

One policy service (the embedded policy, one torch thread) on 127.0.0.1 in this process; each robot
is its own Zenoh session asking for chunks like a sim on the wall clock: an observation (64 px, its
own episode), the reply, then the rest of the chunk's execution time (4 actions at 15 Hz) before the
next query. Every setting runs with `batch_window_s` = 0 (one query at a time, as before batching)
and 0.005 (the default). Per setting: aggregate chunks/s, each chunk's reply time (p50/p95/max),
and how many replies came within the sim's chunk deadline (0.5 s) — a chunk over it is a hold —
and how many were refused stale (waited over `infer_max_wait_s` = 0.3 s for the decoder: a hold too).
Reply times are over every reply, stale refusals included.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time

import numpy as np
import torch
import zenoh

from tokensteer_policy.engine import PolicyEngine
from tokensteer_policy.service import PolicyService
from tokensteer_policy.settings import PolicySettings
from tokensteer_policy.testing import make_obs
from tokensteer_proto import codec
from tokensteer_proto.messages import ActionChunk
from tokensteer_proto.settings import ZenohSettings
from tokensteer_proto.testing import unique_namespace

CHUNK_PERIOD_S = 4 / 15
"""A chunk's execution time on the wall clock (execute 4 at 15 Hz): when a sim asks again."""
DEADLINE_S = 0.5
"""The sim's chunk deadline (`chunk_timeout_s`)."""


def robot(session: zenoh.Session, key: str, i: int, chunks: int, side: int, out: list) -> None:
    for n in range(chunks + 1):  # the first is a warm-up (not counted)
        obs = make_obs(1000 * i + n, episode_id=f"robot-{i}", side=side)
        t0 = time.perf_counter()
        reply = next(iter(session.get(key, payload=codec.encode(obs), timeout=30.0)), None)
        took = time.perf_counter() - t0
        if reply is None:
            kind = "none"
        elif reply.ok is not None:
            kind = "ok" if codec.decode(reply.ok.payload.to_bytes(), ActionChunk).valid else "invalid"
        else:
            kind = reply.err.payload.to_bytes().decode().split(":", 1)[0]
        if n:
            out.append((took, kind))
        time.sleep(max(0.0, CHUNK_PERIOD_S - took))


def measure(engine: PolicyEngine, robots: int, window: float, chunks: int) -> dict:
    s = PolicySettings(namespace=unique_namespace(), instance="bench", steering_enabled=False, batch_window_s=window,
                       log_level="ERROR", zenoh=ZenohSettings(listen=["tcp/127.0.0.1:0"]))
    side = (engine.image_size or (64, 64))[0]
    with PolicyService(s, engine) as svc:
        conf = ZenohSettings(connect=svc.listen_locators()).to_config()
        sessions = [zenoh.open(conf) for _ in range(robots)]
        results: list = []
        threads = [threading.Thread(target=robot, args=(sessions[i], svc.keys.policy_infer, i, chunks, side, results))
                   for i in range(robots)]
        c0, t0 = time.process_time(), time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        for session in sessions:
            session.close()
        counters = svc.counters.snapshot()
    times = np.array([t for t, _ in results])
    kinds = [k for _, k in results]
    ok = [t for t, k in results if k == "ok"]
    return {"robots": robots, "batch_window_s": window, "chunks": len(results), "wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
            "chunks_per_s": round(kinds.count("ok") / wall, 2),
            "reply_ms_p50": round(float(np.percentile(times, 50)) * 1e3), "reply_ms_p95": round(float(np.percentile(times, 95)) * 1e3),
            "reply_ms_max": round(float(times.max()) * 1e3),
            "within_deadline": sum(t <= DEADLINE_S for t in ok), "stale": kinds.count("StaleError"),
            "other": len(kinds) - kinds.count("ok") - kinds.count("StaleError"),
            "rows_per_pass": round(counters.get("batch_rows", 0) / max(counters.get("batch_passes", 0), 1), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--windows", type=float, nargs="+", default=[0.0, 0.005])
    ap.add_argument("--chunks", type=int, default=4, help="counted chunks per robot (after one warm-up)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    engine = PolicyEngine.from_settings(PolicySettings(backend="embedded", device="cpu"))
    load = [os.getloadavg()[0]]
    rows = []
    for n in args.robots:
        for w in args.windows:
            rows.append(measure(engine, n, w, args.chunks))
            load.append(os.getloadavg()[0])
            print(json.dumps(rows[-1]), flush=True)
    print(f"\nload average (1 min) during the run: {min(load):.1f}-{max(load):.1f}")
    print("| robots | batch_window_s | chunks/s (all robots) | reply ms p50 / p95 / max | within 0.5 s | refused stale | rows a pass |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['robots']} | {r['batch_window_s']} | {r['chunks_per_s']} | {r['reply_ms_p50']} / {r['reply_ms_p95']} / "
              f"{r['reply_ms_max']} | {r['within_deadline']}/{r['chunks']} | {r['stale']} | {r['rows_per_pass']} |")


if __name__ == "__main__":
    main()
