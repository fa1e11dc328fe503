"""Batched decode throughput on a FULL-SIZE π0-FAST architecture (gemma_2b, SigLIP So400m, vocab
257152, 224 px, bf16, random weights) on CUDA, batch 1-64. Prepared; NOT run here (no GPU was lent).

    uv run python benchmarks/bench_decode_batch_gpu.py [--batches 1 4 16 64] [--out result.json]

For each batch size B: B steered decodes (w = 0, 2, 4, 6 in turn, b = 0, grammar on, greedy, at most
`--max-len` tokens: a random model decodes long spans) batched and the same B one at a time, in the
same run, timed on the wall clock with CUDA synchronised; best of `--repeats`; rows checked identical.
Expected: ~5-8 min on one H100 (build ~1 min; the one-at-a-time side dominates: 85 decodes a repeat),
~25 GB of GPU memory at peak (fp32 init, then bf16; a batch of 64 rows of ~600 cached positions adds
~2 GB of KV cache). Exits with status 2 at once without CUDA; `--tiny-cpu` checks the script on the
tiny architecture on CPU. Never in CI.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main(args: argparse.Namespace) -> int:
    import decode_common as bench  # benchmarks/ is on sys.path when this script runs
    if bench.cuda_missing("bench_decode_batch_gpu", args.tiny_cpu):
        return 2
    from tokensteer_policy.testing import make_obs

    model, _codec, grammar, fast, info = bench.random_pi0fast(args.tiny_cpu, args.dtype)
    side = info["image_side"]
    obs = [model.prepare(make_obs(i, side=side)) for i in range(8)]
    t = bench.batch_throughput(model, grammar, obs, bench.steering_from(fast, 10, 8), batches=args.batches,
                               max_len=args.max_len, repeats=args.repeats, clock=time.perf_counter)
    result = {**{k: v for k, v in info.items() if k != "image_side"}, "timing": t}
    bench.report(result, bench.format_batch_table(t), args.out, "bench_decode_batch_gpu.json")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16, 64])
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--max-len", type=int, default=60)
    p.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--tiny-cpu", action="store_true")
    raise SystemExit(main(p.parse_args()))
