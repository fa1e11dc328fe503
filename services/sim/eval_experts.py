"""Success rate of every task's scripted expert over N seeds (no rendering).

    uv run python services/sim/eval_experts.py [--seeds 20] [--tasks block_bowl drawer ...]
"""

from __future__ import annotations

import argparse
import json
import time

from tokensteer_sim.env import SimEnv, run_expert
from tokensteer_sim.tasks import task_names


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=20, help="episodes per task (seeds 0..N-1)")
    parser.add_argument("--tasks", nargs="*", default=None, help="tasks to evaluate (default: all registered)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args()
    results = {}
    for task in args.tasks or task_names():
        env = SimEnv(task, render=False)
        t0 = time.perf_counter()
        outcomes = [run_expert(env, seed) for seed in range(args.seeds)]
        wall = time.perf_counter() - t0
        wins = [s for ok, s in outcomes if ok]
        results[task] = {
            "success": len(wins) / len(outcomes),
            "episodes": len(outcomes),
            "failed_seeds": [seed for seed, (ok, _) in enumerate(outcomes) if not ok],
            "mean_steps": sum(wins) / len(wins) if wins else None,
            "wall_s": round(wall, 2),
        }
        env.close()
    if args.json:
        print(json.dumps(results))
    else:
        print(f"{'task':18s} {'success':>8s} {'mean steps':>11s} {'wall s':>7s}  failed seeds")
        for task, r in results.items():
            steps = f"{r['mean_steps']:.1f}" if r["mean_steps"] else "-"
            print(f"{task:18s} {r['success']:8.0%} {steps:>11s} {r['wall_s']:7.1f}  {r['failed_seeds']}")
    return 0 if all(r["success"] >= 0.95 for r in results.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
