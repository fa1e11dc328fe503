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
import json
import os
import sys
import tempfile
import time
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
    import torch

    if not args.tiny_cpu and not torch.cuda.is_available():
        print("bench_decode_gpu: CUDA is not available; this benchmark needs a GPU (use --tiny-cpu to check the script).",
              file=sys.stderr)
        return 2
    import numpy as np
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy

    import decode_common as bench  # benchmarks/ is on sys.path when this script runs
    from tokensteer_policy.action_codec import ActionCodec
    from tokensteer_policy.grammar import FastGrammar
    from tokensteer_policy.lerobot_backend import Pi0FastModel
    from tokensteer_policy.testing import make_obs
    from tokensteer_policy.tiny import TinyArch, architecture, build_text_tokenizer, random_chunks, tiny_config
    from tokensteer_proto.fast import FastTokenizer
    from tokensteer_proto.messages import NormStats
    from tokensteer_proto.normalize import Normalizer

    device = "cpu" if args.tiny_cpu else "cuda"
    arch = TinyArch() if args.tiny_cpu else None
    vocab = arch.vocab_size if arch else 257152
    root = Path(tempfile.mkdtemp(prefix="gpu-bench-"))
    t0 = time.perf_counter()
    fast = FastTokenizer.fit(random_chunks(2000, 10, 8, seed=0), scale=10.0, vocab_size=1024)
    fast_dir = fast.save(root / "fast")
    text_dir = build_text_tokenizer(root / "text", vocab, fast.vocab_size)
    cfg = tiny_config(arch, text_dir, fast_dir, variant="gemma_2b" if arch is None else "gemma_300m",
                      dtype="float32" if args.tiny_cpu else args.dtype, device=device)
    cfg.max_action_tokens = cfg.max_decoding_steps = 256
    torch.manual_seed(0)
    with architecture(arch), torch.device(device):
        policy = PI0FastPolicy(cfg)
    policy.eval()
    n_params = sum(p.numel() for p in policy.parameters())
    build_s = time.perf_counter() - t0
    model = Pi0FastModel(policy, layout="training", state_q01=np.full(8, -3.0), state_q99=np.full(8, 3.0))
    codec = ActionCodec(policy.action_tokenizer, 10, 8, Normalizer("identity", NormStats(), 8))
    grammar = codec.grammar()
    side = 224 if arch is None else arch.image_size
    steer = bench.steering_from(fast, 10, 8)
    timing = bench.timing(model, grammar, [make_obs(i, side=side) for i in range(args.runs)], steer,
                          max_len=args.max_len, repeats=args.repeats)
    validity = bench.malformed_rate(model, codec, grammar, [make_obs(100 + i, side=side) for i in range(args.validity_runs)],
                                    max_len=args.max_len)
    result = {
        "device": torch.cuda.get_device_name(0) if device == "cuda" else "cpu",
        "dtype": cfg.dtype, "parameters": n_params, "build_s": build_s,
        "fast_vocab": fast.vocab_size, "timing": timing, "validity": validity,
    }
    print(json.dumps({k: v for k, v in result.items() if k not in ("timing", "validity")}))
    print(bench.format_table(timing))
    for k, r in validity.items():
        print(f"{k}: {r['malformed']}/{r['decodes']} malformed {r['reasons']}")
    out = args.out or (Path(os.environ["OUT"]) / "bench_decode_gpu.json" if os.environ.get("OUT") else None)
    if out:
        out.write_text(json.dumps(result, indent=2))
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
