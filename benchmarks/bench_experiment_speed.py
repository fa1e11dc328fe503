"""How fast an experiment's episodes run: in-process (`tokensteer eval`) vs over the services in lockstep.

    uv run python benchmarks/bench_experiment_speed.py [--seeds 3] [--steps 150]

The same steered block_bowl episodes (w = 2, 1 m/s for the first second, the shipped embedded
policy) once in one process and once through the router and the four service processes on sim
time, as `tokensteer experiment` runs them. Prints, for each path, sim seconds per wall second
(the real-time factor: above 1 is faster than real time) and the policy's median decode, and the
service path's cost over the in-process one. The episodes are the same (tests/test_experiments.py
checks it), so the difference is the services' own overhead: messages, clock syncs, processes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tokensteer.training.evaluate import EvalConfig, Runner
from tokensteer.experiments.runner import DeploymentOptions, TrialRunner
from tokensteer.experiments.trials import Trial, control, steer_script
from tokensteer_policy.policy_dir import PolicyDir
from tokensteer_policy.settings import EMBEDDED_EXECUTE_STEPS

DIRECTIONS = ("forward", "left", "back", "right")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=150)
    args = ap.parse_args()
    cases = [(10_000 + i, DIRECTIONS[i % 4]) for i in range(args.seeds)]

    runner = Runner(EvalConfig(checkpoint=PolicyDir.embedded().root, execute=EMBEDDED_EXECUTE_STEPS, max_steps=args.steps, w=2, b=0, magnitude=1.0, steer_s=1.0))
    runner.episode("block_bowl", cases[0][0], None, cases[0][1])  # warm-up: model load, first render
    t0, steps_in = time.perf_counter(), 0
    for seed, d in cases:
        steps_in += runner.episode("block_bowl", seed, None, d)["steps"]
    wall_in = time.perf_counter() - t0

    t0 = time.perf_counter()
    with DeploymentOptions().deployment(report=lambda line: None) as dep:
        start_s = time.perf_counter() - t0
        trials = TrialRunner(dep)
        try:
            records = [trials.run(Trial(key=f"s{s}-{d}", task="block_bowl", seed=s, max_steps=args.steps,
                                        control=control(True, 0, 2), user=steer_script(d, 1.0, 1.0))) for s, d in cases]
        finally:
            trials.close()
    wall_svc = sum(r["timing"]["wall_s"] for r in records)
    steps_svc = sum(r["steps"] for r in records)
    decode = float(np.median([r["timing"]["decode_ms_median"] for r in records if r["timing"]["decode_ms_median"]]))

    rtf_in, rtf_svc = steps_in / 15.0 / wall_in, steps_svc / 15.0 / wall_svc
    print(f"episodes: {len(cases)} x <= {args.steps} steps (in-process {steps_in} steps, services {steps_svc})")
    print(f"in-process:        {wall_in:7.1f} s wall, {rtf_in:5.2f}x real time")
    print(f"services, lockstep: {wall_svc:7.1f} s wall, {rtf_svc:5.2f}x real time "
          f"(deployment start {start_s:.0f} s not counted); policy decode median {decode:.0f} ms")
    print(f"service path / in-process wall time: {wall_svc / steps_svc / (wall_in / steps_in):.2f}x per step")


if __name__ == "__main__":
    main()
