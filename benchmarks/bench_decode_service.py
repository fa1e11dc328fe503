"""The policy's decode in this process and inside the policy service, same model, same run, as
ratios (this box is shared: absolute times are its load, ratios are what count).

    OMP_NUM_THREADS=1 uv run python benchmarks/bench_decode_service.py queries [--obs 12] [--rounds 2] [--deployment]
    OMP_NUM_THREADS=1 uv run python benchmarks/bench_decode_service.py episodes [--phase-s 40] [--rounds 2]

In-process: the embedded policy's `PolicyEngine` (one torch thread, as `tokensteer eval` runs it).
In-service: the policy service the launcher starts (`tokensteer up`'s process, settings and
environment; router on loopback), asked over Zenoh for the same observations. The two alternate
observation by observation, so both see the same load. Per observation the benchmark keeps the
in-process decode (`DecodeResult.total_ms`), the service's own decode time (`ActionChunk.decode_ms`)
and the query's round trip; the ratio is the median over observations of service / in-process for
the same observation (the same tokens decoded), next to the ratio of the medians. `--deployment`
starts every service (sim, intent, kinematics too, idle) instead of the policy alone.

`episodes`: the two as a person meets them. In-service: `tokensteer steer`'s deployment (every
service, the sim at 15 Hz wall clock, view images 192 px) runs block_bowl episodes for `--phase-s`,
once with no viewer and once with a subscriber to the camera images as `tokensteer view` has;
every decode's DecodeTrace is kept, and each service's CPU seconds. In-process: `tokensteer
eval`'s loop in this process (render the observation, decode, execute 4 actions; nothing else
runs) for as long, while the deployment idles (no episode). The phases alternate `--rounds` times
so all see the same load. The decodes' token counts differ (other scenes), so beside the total the
ratios are per decoded token ((total - prefill) / tokens) and of the prefill, and the CPU per
token (in-process the decode's thread time; in-service the policy process's CPU over the phase).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tokensteer_policy.engine import PolicyEngine
from tokensteer_policy.settings import PolicySettings
from tokensteer_policy.testing import make_obs
from tokensteer_proto import codec
from tokensteer_proto.messages import ActionChunk, DecodeTrace, EpisodeEvent, Observation

from tokensteer.client import Deployment, DeploymentSettings, PolicySetup, SimSetup
from tokensteer.launcher import state_dir
from tokensteer.steer import KeyPipe, SteerOptions, steer_settings


def uptime() -> str:
    """`uptime`'s line (the load beside every figure)."""
    return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()


def ask(dep: Deployment, obs: Observation, timeout_s: float = 30.0) -> tuple[ActionChunk, float]:
    """The service's chunk for `obs` and the query's round trip (ms)."""
    t0 = time.perf_counter()
    for reply in dep.session.get(dep.keys.policy_infer, payload=codec.encode(obs), timeout=timeout_s):
        if reply.ok is not None:
            return codec.decode(reply.ok.payload.to_bytes(), ActionChunk), (time.perf_counter() - t0) * 1e3
        raise RuntimeError(reply.err.payload.to_string())
    raise RuntimeError("no reply from the policy service")


def stats(v: list[float]) -> dict:
    a = np.asarray(v, dtype=float)
    return {"n": int(a.size), "p50": round(float(np.median(a)), 2), "p95": round(float(np.percentile(a, 95)), 2)}


def measure(engine: PolicyEngine, observations: list[Observation], rounds: int, deployment: bool, report) -> dict:
    """Alternate in-process and in-service decodes of the same observations."""
    only = None if deployment else ("policy",)
    dep = Deployment(DeploymentSettings(only=only), report=lambda line: None, sender="bench")
    rows = []
    with dep:
        dep.policy_spec()
        ask(dep, observations[0])  # the service's first decode warms it, as the engine's below
        engine.infer(observations[0])
        for r in range(rounds):
            for i, obs in enumerate(observations):
                obs = obs.model_copy(update={"stamp": time.time(), "episode_id": f"bench-{r}-{i}"})
                local = engine.infer(obs).result
                chunk, rtt = ask(dep, obs)
                rows.append({"tokens": len(local.fast_ids), "in_process_ms": local.total_ms,
                             "in_service_ms": chunk.decode_ms, "round_trip_ms": rtt,
                             "same_chunk": bool(chunk.valid and local.well_formed[0])})
                report(f"  {'deployment' if deployment else 'policy alone'} round {r + 1} obs {i + 1}: "
                       f"{rows[-1]['tokens']} tokens, in-process {local.total_ms:.1f} ms, "
                       f"in-service {chunk.decode_ms:.1f} ms (round trip {rtt:.1f} ms)")
    ratio = [row["in_service_ms"] / row["in_process_ms"] for row in rows]
    local_ms, service_ms = [row["in_process_ms"] for row in rows], [row["in_service_ms"] for row in rows]
    return {"services": "all (idle)" if deployment else "policy alone", "uptime": uptime(),
            "in_process_ms": stats(local_ms), "in_service_ms": stats(service_ms),
            "round_trip_ms": stats([row["round_trip_ms"] for row in rows]),
            "service_over_in_process": round(float(np.median(ratio)), 2),
            "ratio_of_medians": round(float(np.median(service_ms) / np.median(local_ms)), 2), "rows": rows}


KEYS = ("total_ms", "prefill_ms", "per_token_ms", "tokens")
"""What each decode's row holds (beside the in-process CPU time)."""


def _decode_row(tokens: int, prefill_ms: float, total_ms: float) -> dict:
    return {"tokens": tokens, "prefill_ms": prefill_ms, "total_ms": total_ms,
            "per_token_ms": (total_ms - prefill_ms) / max(1, tokens)}


def in_process_phase(engine: PolicyEngine, seconds: float, seed: int, execute: int) -> list[dict]:
    """`tokensteer eval`'s loop for `seconds`: block_bowl episodes from `seed` on, every decode's row."""
    from tokensteer_sim.env import SimEnv

    side = (engine.image_size or (64, 64))[0]
    env, rows, end = SimEnv("block_bowl", side, side, render=True), [], time.monotonic() + seconds
    while time.monotonic() < end:
        frame, chunks = env.reset(seed), 0
        seed += 1
        while time.monotonic() < end and not env.success() and frame.step < env.task.max_steps:
            obs = Observation.now("bench", frame.step, episode_id=f"bench-{seed}", step=frame.step, exterior_image=frame.exterior,
                                  wrist_image=frame.wrist, joint_position=frame.state.q,
                                  gripper_position=float(np.clip(frame.state.gripper, 0, 1)), instruction=env.instruction)
            cpu = time.thread_time()
            inf = engine.infer(obs, chunk_index=chunks)
            cpu = time.thread_time() - cpu
            chunks += 1
            r = inf.result
            rows.append({**_decode_row(len(r.fast_ids), r.prefill_ms, r.total_ms), "cpu_ms": cpu * 1e3})
            actions = inf.chunk.actions[:execute] if inf.chunk.valid else [None]
            for j, action in enumerate(actions):
                frame = env.step(None if action is None else np.clip(action, -1.0, 1.0), render=j == len(actions) - 1)
    env.close()
    return rows


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def in_service_phase(dep: Deployment, seconds: float, seed: int, viewer: bool) -> tuple[list[dict], dict[str, float]]:
    """The deployment's block_bowl episodes from `seed` on for `seconds`: every decode's row (its
    DecodeTrace) and each service's CPU seconds over the phase. `viewer`: subscribe to the sim's
    camera images as `tokensteer view` does (the sim renders them only for a subscriber)."""
    traces: list[DecodeTrace] = []
    ended: list[EpisodeEvent] = []

    def heard(sample) -> None:  # Zenoh thread: decode and keep only
        if str(sample.key_expr) == dep.keys.policy_trace:
            traces.append(codec.decode(sample.payload.to_bytes(), DecodeTrace))
        else:
            event = codec.decode(sample.payload.to_bytes(), EpisodeEvent)
            if event.kind in ("success", "timeout", "stopped", "error"):
                ended.append(event)

    subs = [dep.session.declare_subscriber(k, heard) for k in (dep.keys.policy_trace, dep.keys.sim_events)]
    if viewer:
        subs.append(dep.session.declare_subscriber(dep.keys.sim_cameras, lambda sample: None))
    assert dep.launcher is not None
    pids = {name: proc.pid for name, proc in dep.launcher.processes.items()}
    cpu = {name: cpu_s(pid) for name, pid in pids.items()}
    try:
        end, episodes = time.monotonic() + seconds, 0
        dep.start_episode("block_bowl", seed, max_steps=100_000)
        while time.monotonic() < end:
            time.sleep(0.2)
            if len(ended) > episodes:
                episodes = len(ended)
                dep.start_episode("block_bowl", seed + episodes, max_steps=100_000)
        dep.stop_episode()
        cpu = {name: round(cpu_s(pid) - cpu[name], 2) for name, pid in pids.items()}
        time.sleep(0.5)  # the last traces go out on the policy's next tick
    finally:
        for sub in subs:
            sub.undeclare()
    return [_decode_row(len(t.ids), t.prefill_ms, t.total_ms) for t in traces], cpu


def episodes(engine: PolicyEngine, seconds: float, rounds: int, report) -> dict:
    """Alternate the steering deployment's episodes and eval's in-process loop; their decodes' ratios."""
    options = SteerOptions(viewer="none", max_steps=100_000)
    namespace = f"bench-decode-{uuid.uuid4().hex[:8]}"
    run_dir = state_dir() / "runs" / namespace
    run_dir.mkdir(parents=True, exist_ok=True)
    pipe = KeyPipe(run_dir / "keys.fifo")  # the keyboard plugin's input; nobody types
    # the chunk deadline and queue wait of bench_steer_latency: a loaded box's decode is measured, not dropped
    settings = steer_settings(options, pipe.path, namespace, view=False, sim=SimSetup(chunk_timeout_s=2.0),
                              policy=PolicySetup(infer_max_wait_s=1.2))
    local: list[dict] = []
    service: dict[str, list[dict]] = {"no viewer": [], "viewer": []}
    loads: list[str] = []
    cpu: dict[str, list[dict[str, float]]] = {"no viewer": [], "viewer": []}
    with contextlib.closing(pipe), Deployment(replace(settings, state_file=None), report=lambda line: None, sender="bench") as dep:
        execute = dep.policy_spec().execute_steps or 4
        engine.infer(make_obs(0, side=64))  # warm, as the service's first decodes warm it
        for r in range(rounds):
            for watch in ("no viewer", "viewer"):
                loads.append(uptime())
                got, used = in_service_phase(dep, seconds, 1000 * r, viewer=watch == "viewer")
                service[watch] += got
                cpu[watch].append(used)
                report(f"  round {r + 1}: in-service ({watch}) {len(got)} decodes, per token "
                       f"{stats([g['per_token_ms'] for g in got])}, CPU s per service {used}; {loads[-1]}")
            loads.append(uptime())
            got = in_process_phase(engine, seconds, 1000 * r, execute)
            local += got
            report(f"  round {r + 1}: in-process {len(got)} decodes, per token {stats([g['per_token_ms'] for g in got])}; {loads[-1]}")
    # CPU per decoded token: in-process each decode's thread time; in-service the policy process's
    # CPU over the phases (its loop and traces included, a few %) over the tokens of its decodes
    local_cpu = sum(x["cpu_ms"] for x in local) / sum(x["tokens"] for x in local)
    out: dict = {"mode": "episodes", "uptime": loads + [uptime()], "phase_s": seconds,
                 "in_process": {k: stats([x[k] for x in local]) for k in KEYS}, "in_service": {}}
    for watch, rows in service.items():
        service_cpu = 1e3 * sum(c["policy"] for c in cpu[watch]) / sum(x["tokens"] for x in rows)
        figures = {k: stats([x[k] for x in rows]) for k in KEYS}
        out["in_service"][watch] = {
            **figures, "over_in_process": {k: round(figures[k]["p50"] / out["in_process"][k]["p50"], 2) for k in KEYS},
            "cpu_ms_per_token": {"in_process": round(local_cpu, 2), "in_service": round(service_cpu, 2),
                                 "ratio": round(service_cpu / local_cpu, 2)},
            "service_cpu_s": cpu[watch]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=("queries", "episodes"))
    ap.add_argument("--obs", type=int, default=12, help="queries: observations (random 64 px scenes) per round.")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--deployment", action="store_true", help="queries: start every service, not the policy alone.")
    ap.add_argument("--phase-s", type=float, default=40.0, help="episodes: seconds of each phase.")
    ap.add_argument("--out", type=Path, default=None, help="Write the figures as JSON here.")
    a = ap.parse_args()
    torch.set_num_threads(1)
    engine = PolicyEngine.from_settings(PolicySettings(device="cpu"))
    print(f"start: {uptime()}; torch threads here {torch.get_num_threads()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    if a.mode == "queries":
        result = measure(engine, [make_obs(i, side=64) for i in range(a.obs)], a.rounds, a.deployment, print)
        print(f"{result['services']}: in-process {result['in_process_ms']}, in-service {result['in_service_ms']}, "
              f"round trip {result['round_trip_ms']}; in-service / in-process (median of per-observation ratios) "
              f"{result['service_over_in_process']}x, ratio of medians {result['ratio_of_medians']}x; {result['uptime']}")
    else:
        result = episodes(engine, a.phase_s, a.rounds, print)
        print(f"in-process: {({k: result['in_process'][k] for k in KEYS})}")
        for watch, r in result["in_service"].items():
            print(f"in-service ({watch}): {({k: r[k] for k in KEYS})}; in-service / in-process (p50) {r['over_in_process']}; "
                  f"CPU ms per decoded token (prefill included) {r['cpu_ms_per_token']}; services' CPU s per phase {r['service_cpu_s']}")
        print(f"uptime at each phase: {result['uptime']}")
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(result, indent=2))
        print(f"written to {a.out}")


if __name__ == "__main__":
    main()
