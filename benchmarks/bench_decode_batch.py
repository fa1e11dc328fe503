"""Decode throughput (chunks per CPU-second) of the batched Token Steering decoder vs batch size.

    OMP_NUM_THREADS=1 uv run python benchmarks/bench_decode_batch.py [--batches 1 4 16 64] [--checkpoint DIR]

Default model: the shipped embedded policy (64-px cameras, its own tokenizers); `--tiny` the tiny
random π0-FAST. For each batch size B: B steered decodes (w = 0, 2, 4, 6 in turn, b = 0, grammar on,
greedy) in one batched decode and the same B one at a time, in the same run, timed by the process's
CPU time (this box is shared: wall time would count other jobs); best of `--repeats`. Rows are
checked identical to their single decodes. `bench_decode_batch_gpu.py` is the full-size version.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16, 64])
    ap.add_argument("--checkpoint", type=Path, default=None, help="a policy directory (default: the embedded policy)")
    ap.add_argument("--tiny", action="store_true", help="the tiny random π0-FAST instead")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    import decode_common as bench  # benchmarks/ is on sys.path when this script runs
    from tokensteer_policy.engine import PolicyEngine
    from tokensteer_policy.settings import PolicySettings
    from tokensteer_policy.testing import make_obs
    from tokensteer_proto import fast

    torch.set_num_threads(1)
    if args.tiny:
        settings = PolicySettings(backend="tiny", tiny_dir=Path(tempfile.mkdtemp()) / "tiny", device="cpu")
    elif args.checkpoint:
        settings = PolicySettings(backend="checkpoint", policy_dir=args.checkpoint, device="cpu")
    else:
        settings = PolicySettings(backend="embedded", device="cpu")
    e = PolicyEngine.from_settings(settings)
    tok = fast.load_blob(e.tokenizer_files, time_horizon=e.horizon, action_dim=e.action_dim)
    side = (e.image_size or (64, 64))[0]
    obs = [e.model.prepare(make_obs(i, side=side)) for i in range(8)]
    load0 = os.getloadavg()[0]
    t = bench.batch_throughput(e.model, e.grammar, obs, bench.steering_from(tok, e.horizon, e.action_dim),
                               batches=args.batches, max_len=e.max_len, repeats=args.repeats, clock=time.process_time)
    load = (load0, os.getloadavg()[0])
    print(f"model: {settings.backend}; {platform.processor() or platform.machine()}, 1 torch thread; "
          f"load average {min(load):.1f}-{max(load):.1f}; CPU time")
    print(bench.format_batch_table(t))
    if args.out:
        args.out.write_text(json.dumps({"model": settings.backend, "load": load, "timing": t}, indent=2))


if __name__ == "__main__":
    main()
