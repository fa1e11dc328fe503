"""Many robots, one policy: aggregate episodes an hour through the services, 1 sim vs N sims.

    OMP_NUM_THREADS=1 uv run python benchmarks/bench_robots.py [--robots 1 8] [--episodes 16] [--steps 150]

For each robot count, a deployment as `tokensteer experiment --robots N` starts it (sim time,
lockstep, the shipped embedded policy; with N > 1 the policy collects 5 ms and decodes the robots'
queries in shared batches) runs the same steered block_bowl episodes (w = 2, 1 m/s for the first
second, directions in turn), every robot taking the next episode when its own ends. Prints the
wall time of the episodes (the deployment's start is not counted), episodes an hour, the policy's
rows a pass, holds (a chunk that missed its deadline; in lockstep none should) and whether each
episode's record equals the one-robot run's (the same seeds).
"""

from __future__ import annotations

import argparse
import time

from tokensteer.experiments.run import run_trials
from tokensteer.experiments.runner import DeploymentOptions, TrialRunner
from tokensteer.experiments.trials import Trial, control, steer_script

DIRECTIONS = ("forward", "left", "back", "right")
SAME = ("steps", "success", "picked", "tokens_forced", "holds")


def trials(n: int, steps: int) -> list[Trial]:
    return [Trial(key=f"s{20_000 + i}-{DIRECTIONS[i % 4]}", task="block_bowl", seed=20_000 + i, max_steps=steps,
                  control=control(True, 0, 2), user=steer_script(DIRECTIONS[i % 4], 1.0, 1.0)) for i in range(n)]


def run(robots: int, plan: list[Trial]) -> dict:
    t0 = time.perf_counter()
    with DeploymentOptions(robots=robots).deployment(report=lambda line: None) as dep:
        start_s = time.perf_counter() - t0
        counters = dep.counters("policy")
        runners = [TrialRunner(r) for r in dep.robots]
        records: dict[str, dict] = {}
        try:
            t1 = time.perf_counter()
            run_trials(runners, plan, lambda trial, rec: records.__setitem__(trial.key, rec), report=print)
            wall = time.perf_counter() - t1
            time.sleep(1.5)  # one more heartbeat: the counters of the last passes
        finally:
            for r in runners:
                r.close()
            policy = counters.latest()
            counters.close()
    passes, rows = policy.get("batch_passes", 0), policy.get("batch_rows", 0)
    return {"robots": robots, "start_s": start_s, "wall_s": wall, "episodes": len(records),
            "per_hour": len(records) / wall * 3600, "rows_a_pass": rows / passes if passes else 1.0,
            "holds": sum(int(r.get("holds") or 0) for r in records.values()),
            "steps": sum(r["steps"] for r in records.values()), "records": records}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--steps", type=int, default=150)
    args = ap.parse_args()
    plan = trials(args.episodes, args.steps)
    results = [run(n, plan) for n in args.robots]
    base = results[0]
    print(f"{args.episodes} steered block_bowl episodes of <= {args.steps} steps (seeds 20000..), lockstep, embedded policy")
    print("| robots | start s | episodes wall s | episodes / h | vs first | rows a pass | holds | steps | records equal the first's |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        same = all(all(r["records"][k][f] == base["records"][k][f] for f in SAME) for k in base["records"])
        print(f"| {r['robots']} | {r['start_s']:.0f} | {r['wall_s']:.0f} | {r['per_hour']:.0f} | "
              f"{r['per_hour'] / base['per_hour']:.2f}x | {r['rows_a_pass']:.1f} | {r['holds']} | {r['steps']} | {same} |")


if __name__ == "__main__":
    main()
