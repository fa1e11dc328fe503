"""Chunk decode time with Token Steering (w in {0,2,4,6}, b=0) vs plain LeRobot decoding, same model,
same run, as ratios; and the malformed-decode rate with and without the grammar constraint.

    OMP_NUM_THREADS=1 uv run python benchmarks/bench_decode.py [--checkpoint DIR]

Default model: the tiny random π0-FAST (built in a temporary directory). `--checkpoint` takes any
LeRobot π0-FAST directory with `text_tokenizer/` and `fast_tokenizer/` beside it (e.g. the
embedded policy).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch


@dataclass
class Args:
    checkpoint: Path | None  # LeRobot π0-FAST checkpoint dir (default: tiny random model)
    runs: int  # observations per timing cell
    validity_runs: int  # observations for the malformed-decode rate (x3 decodes: greedy + 2 seeds)
    out: Path | None  # write the numbers as JSON here


def main(args: Args) -> dict:
    from tokensteer_proto.fast import FastTokenizer
    import decode_common as bench  # benchmarks/ is on sys.path when this script runs
    from tokensteer_policy.engine import PolicyEngine
    from tokensteer_policy.policy_dir import PolicyDir
    from tokensteer_policy.settings import PolicySettings
    from tokensteer_policy.testing import make_obs

    if args.checkpoint is None:
        settings = PolicySettings(backend="tiny", tiny_dir=Path(tempfile.mkdtemp()) / "tiny", device="cpu")
        fast_dir = PolicyDir(settings.tiny_dir).fast_tokenizer
    else:
        settings = PolicySettings(backend="checkpoint", checkpoint=args.checkpoint, device="cpu")
        fast_dir = PolicyDir.around(args.checkpoint).fast_tokenizer
    engine = PolicyEngine.from_settings(settings)
    m = engine.model
    steer = bench.steering_from(FastTokenizer.load(fast_dir), engine.horizon, engine.action_dim)
    obs = [make_obs(i) for i in range(args.runs)]
    t = bench.timing(m, engine.grammar, obs, steer)
    v = bench.malformed_rate(m, engine.codec, engine.grammar, [make_obs(100 + i) for i in range(args.validity_runs)])
    result = {"machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s), CPU",
              "model": str(args.checkpoint or "tiny random π0-FAST (width 64, depth 2, vocab 4096)"),
              "timing": t, "validity": v}
    print(bench.format_table(t))
    for k, r in v.items():
        print(f"{k}: {r['malformed']}/{r['decodes']} malformed ({100 * r['rate']:.0f} %) {r['reasons']}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--validity-runs", type=int, default=10)
    p.add_argument("--out", type=Path, default=None)
    main(Args(**vars(p.parse_args())))
