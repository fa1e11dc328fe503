"""Episodes per core-hour of `tokensteer eval` at K = 1, 4, 16 episodes in lockstep, side by side.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 uv run python benchmarks/bench_eval_batch.py [--episodes 32] [--ks 1 4 16]

The same steered block_bowl episodes (the paper's protocol: w = 2, b = 0, 1 m/s toward one block
for the first second; the shipped embedded policy, execute 4, the task's 600-step limit; seeds
10000.., directions in turn) run in one process at each K in turn, plus "today's" K = 1 (cameras
rendered at every control step, as before the lockstep change; `--no-baseline` skips it).
Episodes per core-hour = episodes / the process's CPU time (all its threads, rendering included),
so other jobs on a shared machine do not count against it; the wall-clock rate is printed beside
it. Every K's rows are checked against K = 1's (all but timings): the numbers are only comparable
because the episodes are the same.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from tokensteer.training.evaluate import EvalConfig, Runner
from tokensteer.training.lockstep import run_lockstep
from tokensteer_policy.policy_dir import PolicyDir

DIRECTIONS = ("forward", "left", "back", "right")
TIMING = {"decode_ms", "wall_s"}


class EveryStep(Runner):
    """Today's loop: the cameras render at every control step, read or not."""

    def env(self, task: str, slot: int = 0):
        env = super().env(task, slot)
        if not getattr(env, "_every_step", False):
            plain = env.step
            env.step = lambda action, hold=False, render=True: plain(action, hold, True)
            env._every_step = True
        return env


def measure(runner: Runner, jobs: list, k: int) -> tuple[dict, list[dict]]:
    c0, t0 = time.process_time(), time.perf_counter()
    rows = run_lockstep(runner, jobs, k)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    return {"K": k, "episodes": len(rows), "cpu_s": round(cpu, 1), "wall_s": round(wall, 1),
            "episodes_per_core_hour": round(len(rows) / cpu * 3600, 1), "episodes_per_wall_hour": round(len(rows) / wall * 3600, 1),
            "steps": sum(r["steps"] for r in rows), "success": sum(r["success"] for r in rows)}, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--ks", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--max-steps", type=int, default=None, help="default: the task's own limit (600)")
    ap.add_argument("--no-baseline", action="store_true", help="skip today's K = 1 (rendering every step)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    cfg = EvalConfig(checkpoint=PolicyDir.embedded().root, execute=4, max_steps=args.max_steps, w=2, b=0, magnitude=1.0, steer_s=1.0)
    jobs = [(cfg, "block_bowl", 10_000 + i // 4, None, DIRECTIONS[i % 4]) for i in range(args.episodes)]
    runner = Runner(cfg)
    runner.episode("block_bowl", 0, None, None)  # warm-up: model load, first render (not counted)
    load = [os.getloadavg()[0]]
    results, reference = [], None
    settings = [("today (K = 1, render every step)", EveryStep(cfg), 1)] if not args.no_baseline else []
    settings += [(f"K = {k}", runner, k) for k in args.ks]
    for name, r, k in settings:
        for slot in range(k):  # each slot's env, made once per eval (its renderer's GL context costs ~0.35 s
            r.env("block_bowl", slot)  # of CPU), is set-up like the model's load: not counted
        res, rows = measure(r, jobs, k)
        stripped = [{key: v for key, v in row.items() if key not in TIMING} for row in rows]
        reference = reference or stripped
        res["setting"], res["rows_equal_first"] = name, sum(a == b for a, b in zip(reference, stripped))
        load.append(os.getloadavg()[0])
        results.append(res)
        print(json.dumps(res), flush=True)
    base = results[0]["episodes_per_core_hour"]
    print(f"\nload average (1 min) during the run: {min(load):.1f}-{max(load):.1f}")
    print("| setting | episodes | CPU s | wall s | episodes / core-hour | vs first | episodes / wall-hour | rows equal to first's |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['setting']} | {r['episodes']} | {r['cpu_s']} | {r['wall_s']} | {r['episodes_per_core_hour']} | "
              f"{r['episodes_per_core_hour'] / base:.2f}x | {r['episodes_per_wall_hour']} | {r['rows_equal_first']}/{r['episodes']} |")
    if args.out:
        args.out.write_text(json.dumps({"results": results, "load": load}, indent=2))


if __name__ == "__main__":
    main()
