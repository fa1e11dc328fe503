"""Token Steering vs LeRobot decode time on a FULL-SIZE π0-FAST architecture (PaliGemma gemma_2b,
SigLIP So400m, vocab 257152, 224 px, bf16) with random weights, on CUDA. Not run here (no GPU).

    uv run python benchmarks/bench_decode_gpu.py [--runs 4] [--out result.json]

Expected to take ~3-5 min on one H100 (build ~1 min; 4 widths x 4 observations x 2 repeats of
TS and LeRobot decodes; 18 validity decodes of <= 120 tokens). Needs CUDA and ~25 GB of GPU memory
at peak (fp32 init, then bf16); exits with status 2 at once when CUDA is missing. It builds
its own tokenizers (a 257152-entry word-level text tokenizer in PaliGemma's id layout and a FAST
processor fitted on random chunks): nothing is downloaded. `--tiny-cpu` runs the same script on the
tiny architecture on CPU, to check the script itself.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Args:
    runs: int  # observations per timing cell
    repeats: int  # decodes per observation and cell (best kept)
    validity_runs: int  # observations for the malformed-decode rate
    max_len: int  # most tokens in an action span (bounds unconstrained decodes of the random model)
    dtype: str  # bfloat16 or float32
    out: Path | None  # JSON result (default: $OUT/bench_decode_gpu.json when $OUT is set)
    tiny_cpu: bool  # check the script on the tiny model on CPU instead


def main(args: Args) -> int:
    import decode_common as bench  # benchmarks/ is on sys.path when this script runs
    if bench.cuda_missing("bench_decode_gpu", args.tiny_cpu):
        return 2
    from tokensteer_policy.testing import make_obs

    model, codec, grammar, fast, info = bench.random_pi0fast(args.tiny_cpu, args.dtype)
    side = info["image_side"]
    steer = bench.steering_from(fast, 10, 8)
    timing = bench.timing(model, grammar, [make_obs(i, side=side) for i in range(args.runs)], steer,
                          max_len=args.max_len, repeats=args.repeats)
    validity = bench.malformed_rate(model, codec, grammar, [make_obs(100 + i, side=side) for i in range(args.validity_runs)],
                                    max_len=args.max_len)
    result = {**{k: v for k, v in info.items() if k != "image_side"}, "fast_vocab": fast.vocab_size, "timing": timing,
              "validity": validity}
    lines = [f"{k}: {r['malformed']}/{r['decodes']} malformed {r['reasons']}" for k, r in validity.items()]
    bench.report(result, "\n".join([bench.format_table(timing), *lines]), args.out, "bench_decode_gpu.json")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--validity-runs", type=int, default=2)
    p.add_argument("--max-len", type=int, default=120)
    p.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--tiny-cpu", action="store_true")
    raise SystemExit(main(Args(**vars(p.parse_args()))))
