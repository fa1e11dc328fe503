"""Benchmark: direction -> steering tokens compute time and tokens per chunk.

For the six named directions at m = 0.5 and 1.0 m/s, from random reachable poses, it times
`steering_tokens` (Jacobian, damped J⁺, limits, chunk, normalisation, FAST encode, message) and
counts FAST tokens per chunk. Tokens per chunk depend on the tokenizer, so two are fitted here:
`smooth` (policy-like chunks: steering velocities that drift smoothly over the horizon) and
`steering` (constant steering chunks only). Not a test.

    OMP_NUM_THREADS=1 uv run python benchmarks/bench_steering.py [--poses 200] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from tokensteer_kinematics.model import default_model
from tokensteer_kinematics.steering import SteeringSpec, joint_velocity, steering_tokens

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "support"))  # the tests' synthetic data
from synthetic_kinematics import random_reachable_q, synthetic_policy_spec  # noqa: E402
from tokensteer_proto.messages import DIRECTION_VECTORS


@dataclass
class Args:
    poses: int = 200
    """Random reachable start poses per (direction, magnitude)."""
    repeats: int = 5
    """Timed calls per pose."""
    fit_chunks: int = 2000
    """Chunks each tokenizer is fitted on."""
    vocab_size: int = 1024
    """BPE vocabulary size of the fitted tokenizers."""
    seed: int = 0
    json: str | None = None
    """Write the results here as JSON too."""


def bench(args: Args) -> dict:
    rng = np.random.default_rng(args.seed)
    qs = random_reachable_q(rng, args.poses)
    model = default_model()
    results: dict = {"machine": f"{platform.processor() or platform.machine()}, {platform.python_version()}",
                     "args": asdict(args), "tokenizers": {}}
    for data in ("smooth", "steering"):
        spec = SteeringSpec.from_policy_spec(synthetic_policy_spec(args.seed, args.fit_chunks, data=data,
                                                                   vocab_size=args.vocab_size))
        rows = []
        for magnitude in (0.5, 1.0):
            for name, u in DIRECTION_VECTORS.items():
                steering_tokens(name, None, magnitude, qs[0], 0.0, spec, model=model)  # warm up
                times, solve, counts, scales = [], [], [], []
                for q in qs:
                    for _ in range(args.repeats):
                        t0 = time.perf_counter_ns()
                        msg = steering_tokens(name, None, magnitude, q, 0.0, spec, model=model)
                        times.append(time.perf_counter_ns() - t0)
                    t0 = time.perf_counter_ns()
                    joint_velocity(model, q, magnitude * np.asarray(u), spec.horizon_s)
                    solve.append(time.perf_counter_ns() - t0)
                    counts.append(len(msg.ids))
                    scales.append(msg.speed_scale)
                us = np.array(times) / 1e3
                rows.append({
                    "direction": name, "magnitude": magnitude,
                    "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
                    "solve_median_us": float(np.median(solve) / 1e3),
                    "tokens_mean": float(np.mean(counts)), "tokens_min": int(np.min(counts)),
                    "tokens_max": int(np.max(counts)), "speed_scale_mean": float(np.mean(scales)),
                })
        results["tokenizers"][data] = {"vocab_size": spec.tokenizer.vocab_size, "rows": rows}
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for field, default in asdict(Args()).items():
        parser.add_argument(f"--{field.replace('_', '-')}", type=type(default) if default is not None else str, default=default)
    args = Args(**vars(parser.parse_args()))
    res = bench(args)
    print(f"machine: {res['machine']}; {args.poses} poses x {args.repeats} calls per row")
    for data, block in res["tokenizers"].items():
        print(f"\ntokenizer fitted on '{data}' chunks (vocab {block['vocab_size']})")
        print(f"{'direction':>9} {'m':>4} {'median us':>10} {'p99 us':>8} {'J+ us':>6} {'tokens mean':>11} {'min':>4} {'max':>4} {'speed scale':>11}")
        for r in block["rows"]:
            print(f"{r['direction']:>9} {r['magnitude']:>4.1f} {r['median_us']:>10.1f} {r['p99_us']:>8.1f} {r['solve_median_us']:>6.1f} "
                  f"{r['tokens_mean']:>11.2f} {r['tokens_min']:>4d} {r['tokens_max']:>4d} {r['speed_scale_mean']:>11.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
