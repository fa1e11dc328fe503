"""Chunk decode time of a CONVERTED π0-FAST-DROID through the Token Steering decoder, openpi's layout,
at w ∈ {0, 2, 6}, on CUDA, beside openpi's published ~388 ms for pi0_fast_droid on an RTX 4090.
Prepared, NOT run here: no GPU was lent to the session that wrote it, so it has no measured numbers.

    uv run python benchmarks/bench_openpi_gpu.py                      # random weights, the converted shape
    uv run python benchmarks/bench_openpi_gpu.py --policy-dir DIR     # a real `tokensteer convert openpi` output
    uv run python benchmarks/bench_openpi_gpu.py --tiny-cpu           # check the script on CPU (tiny shape)

Without `--policy-dir` it builds the architecture a converted pi0_fast_droid has — LeRobot's
`PI0FastPytorch` from the converter's own config (`convert.openpi.droid_config`: gemma_2b, So400m/14,
224 px, 3 cameras, 8-dim actions, chunk 10; the full-size mapping test proves its 604 tensors are
exactly what the converter writes) with random weights, and the project's stand-in tokenizers
(byte-level PaliGemma-layout text ids, a public-layout FAST processor): nothing is downloaded.
Decoding is the service's: `Pi0FastModel(layout="openpi")` (one position skipped after the prefill),
grammar constraint on, window [0, w). LeRobot's own decode of the same token count is timed beside
it. Random weights do not emit the end marker on their own, so the grammar sets every chunk's length;
a real checkpoint's token counts differ. openpi's 388 ms (4090, its JAX sampler, its own chunk
lengths) is a published figure, not re-measured here: compare with care. ~20 GB of GPU memory
(built in fp32, run in bf16). Exits with status 2 at once when CUDA is missing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

OPENPI_4090_MS = 388.0
"""openpi's README: pi0_fast_droid inference on an RTX 4090 (the figure the issue compares against)."""
WIDTHS = (0, 2, 6)


@dataclass
class Args:
    policy_dir: Path | None  # a converted policy directory (default: random weights of the converted shape)
    runs: int  # observations per timing cell
    repeats: int  # decodes per observation and cell (best kept)
    max_len: int  # most tokens in an action span
    dtype: str  # bfloat16 or float32
    out: Path | None  # JSON result (default: $OUT/bench_openpi_gpu.json when $OUT is set)
    tiny_cpu: bool  # the tiny converted shape on CPU, to check the script


def build_model(args: Args, device: str):
    """(model, grammar, FAST tokenizer for steering, description) for the benchmark."""
    import numpy as np
    import torch

    from tokensteer_policy.lerobot_backend import Pi0FastModel
    from tokensteer_proto import fast as fastlib

    if args.policy_dir is not None:
        from tokensteer_policy.engine import PolicyEngine
        from tokensteer_policy.settings import PolicySettings

        engine = PolicyEngine.from_settings(PolicySettings(backend="checkpoint", policy_dir=args.policy_dir,
                                                           device=device, dtype=args.dtype))
        tok = fastlib.load_blob(dict(engine.tokenizer_files), time_horizon=engine.horizon, action_dim=engine.action_dim)
        return engine.model, engine.grammar, tok, f"converted policy directory {args.policy_dir}"

    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy

    from tokensteer_policy.action_codec import ActionCodec
    from tokensteer_policy.convert.openpi import architecture_of, droid_config
    from tokensteer_policy.convert.mapping import FULL_SIZE, OpenpiShapes
    from tokensteer_policy.convert.standins import build_byte_text_tokenizer, build_fast_standin
    from tokensteer_policy.tiny import architecture
    from tokensteer_proto.messages import NormStats
    from tokensteer_proto.normalize import Normalizer

    shapes = FULL_SIZE if not args.tiny_cpu else OpenpiShapes(
        width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16, vocab_size=257_152,
        vision_width=16, vision_depth=1, vision_heads=2, vision_mlp=32, patch_size=14, image_size=224)
    arch = architecture_of(shapes)
    root = Path(tempfile.mkdtemp(prefix="openpi-gpu-bench-"))
    text_dir = build_byte_text_tokenizer(root / "text", shapes.vocab_size)
    fast_dir = build_fast_standin(root / "fast")
    cfg = droid_config(arch, text_dir, fast_dir, dtype="float32" if args.tiny_cpu else args.dtype)
    cfg.device = device
    torch.manual_seed(0)
    with architecture(arch), torch.device(device):
        policy = PI0FastPolicy(cfg)
    policy.eval()
    model = Pi0FastModel(policy, layout="openpi", state_clip=False,
                         state_q01=np.full(8, -3.0), state_q99=np.full(8, 3.0))
    codec = ActionCodec(policy.action_tokenizer, 10, 8, Normalizer("identity", NormStats(), 8))
    tok = fastlib.load_blob(fastlib.to_blob(fast_dir), time_horizon=10, action_dim=8)
    n = sum(p.numel() for p in policy.parameters())
    return model, codec.grammar(), tok, f"random weights, converted pi0_fast_droid shape ({n / 1e9:.2f} B parameters)"


def main(args: Args) -> int:
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import decode_common as bench
    if bench.cuda_missing("bench_openpi_gpu", args.tiny_cpu):
        return 2

    from tokensteer_policy.testing import constant_chunk, make_obs

    device = "cpu" if args.tiny_cpu else "cuda"
    t0 = time.perf_counter()
    model, grammar, tok, what = build_model(args, device)
    build_s = time.perf_counter() - t0
    steer = lambda i: tok.encode(constant_chunk(i, amp=0.5)).tolist()  # noqa: E731
    timing = bench.timing(model, grammar, [make_obs(i, side=224) for i in range(args.runs)], steer,
                          widths=WIDTHS, max_len=args.max_len, repeats=args.repeats)
    result = {"device": torch.cuda.get_device_name(0) if device == "cuda" else "cpu", "model": what,
              "layout": model.layout, "position_skip": model.position_skip,
              "dtype": "float32" if args.tiny_cpu else args.dtype, "build_s": build_s,
              "timing": timing, "openpi_published_4090_ms": OPENPI_4090_MS}
    bench.report(result, bench.format_table(timing), args.out, "bench_openpi_gpu.json")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy-dir", type=Path, default=None)
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--max-len", type=int, default=120)
    p.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--tiny-cpu", action="store_true")
    raise SystemExit(main(Args(**vars(p.parse_args()))))
