"""Peak memory of `tokensteer convert openpi` on a synthetic FULL-SIZE openpi tree (π0-FAST-DROID's
shapes: gemma_2b + So400m/14, 2.92 B parameters, random values), measured, not estimated.

    OMP_NUM_THREADS=1 uv run python benchmarks/bench_convert_memory.py --root /tmp/openpi-full \
        [--disk-dtype bfloat16|float32] [--out-dtype float32|bfloat16] [--chunk-rows N] [--keep]

1. Writes the 32 leaves as an orbax-style OCDBT + zarr tree with tensorstore (`convert.orbax`),
   slice by slice, each leaf one chunk by default (what a single-device save writes; the worst
   case for memory: a scanned leaf's whole chunk is decoded at once), plus a norm_stats.json.
2. Converts it in a child process (`tokensteer convert openpi`) and reads the child's peak RSS
   (`wait4` rusage) and wall time.
3. Prints the bound the converter is built to: a baseline (torch + LeRobot + tensorstore imported,
   the meta-device model) + the largest decoded on-disk chunk + two output-sized tensors
   (a slice and its converted copy), and compares.

Disk: the tree (5.8 GB bf16 / 11.7 GB fp32) + the output (13.8 GB fp32 / 6.9 GB bf16). Not run in CI.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tokensteer_policy.convert.mapping import FULL_SIZE, plan
from tokensteer_policy.convert.orbax import create_leaf, on_disk
from tokensteer_policy.convert.openpi import DROID_ACTION_DIM
from tokensteer_policy.policy_dir import PolicyDir

GB = 1024**3


@dataclass
class Args:
    root: Path  # where the synthetic tree and the converted directory go
    disk_dtype: str  # on-disk dtype of the synthetic tree
    out_dtype: str  # dtype of the written model.safetensors
    chunk_rows: int | None  # chunk the first axis (default: one chunk per leaf)
    keep: bool  # keep the tree and the output afterwards
    out: Path | None  # JSON result


def write_synthetic_tree(src: Path, dtype: str, chunk_rows: int | None) -> float:
    """Write the full-size tree, each leaf in one write (a partial write of an OCDBT chunk rewrites
    the whole chunk). The values are a 1 MiB random pattern repeated (the shared 2-core box cannot
    draw and compress 2.9 B random numbers in reasonable time): memory does not depend on the values,
    the decoded chunk sizes are the real ones; the conversion's wall time on such data is not a real
    checkpoint's. This writer holds one leaf at a time (2.25 GiB in bf16 at most)."""
    pattern = on_disk(np.random.default_rng(0).standard_normal(1 << 18, dtype=np.float32) * 0.02, dtype)
    t0 = time.perf_counter()
    import tensorstore as ts

    context = ts.Context()
    for name, shape in FULL_SIZE.leaf_shapes().items():
        arr = create_leaf(src / "params", name, shape, dtype=dtype, chunk_rows=chunk_rows, context=context)
        n = math.prod(shape)
        value = np.tile(pattern, -(-n // pattern.size))[:n].reshape(shape)
        arr.write(value).result()
        del value
    stats = {k: {"mean": [0.0] * DROID_ACTION_DIM, "std": [1.0] * DROID_ACTION_DIM,
                 "q01": [-1.0] * DROID_ACTION_DIM, "q99": [1.0] * DROID_ACTION_DIM} for k in ("state", "actions")}
    (src / "assets" / "droid").mkdir(parents=True, exist_ok=True)
    (src / "assets" / "droid" / "norm_stats.json").write_text(json.dumps({"norm_stats": stats}))
    return time.perf_counter() - t0


HWM = ("import atexit, runpy, sys\n"
       "atexit.register(lambda: print('VmHWM_kB', open('/proc/self/status').read().split('VmHWM:')[1].split()[0],"
       " file=sys.stderr))\n")
"""Prefix of a child's program that prints its own peak RSS at exit. /proc's VmHWM is the peak of the
process's memory since its exec; wait4's ru_maxrss is not (Linux carries the parent's high-water mark
across a vfork + exec into it, which made every child look as large as this writer)."""


def run_child(code: str) -> tuple[int, float, float, str]:
    """Run `python -c HWM + code`; return (exit code, its peak RSS in GiB, wall seconds, output tail)."""
    import tempfile

    with tempfile.TemporaryFile("w+") as log:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", HWM + code], stdout=log, stderr=subprocess.STDOUT, text=True)
        wall = time.perf_counter() - t0
        log.seek(0)
        text = log.read()
    peaks = [int(line.split()[1]) for line in text.splitlines() if line.startswith("VmHWM_kB ")]
    return proc.returncode, (peaks[-1] / 1024**2 if peaks else float("nan")), wall, text[-2000:]


def main(args: Args) -> int:
    src, dst = args.root / "openpi_src", args.root / "converted"
    shutil.rmtree(dst, ignore_errors=True)
    if not (src / "params" / "manifest.ocdbt").is_file():
        print(f"writing the synthetic full-size tree to {src} ({args.disk_dtype}) ...", flush=True)
        write_s = write_synthetic_tree(src, args.disk_dtype, args.chunk_rows)
        print(f"  written in {write_s:.0f} s", flush=True)
    item = 2 if args.disk_dtype == "bfloat16" else 4
    shapes = FULL_SIZE.leaf_shapes()
    largest_chunk = max(math.prod(s) for s in shapes.values()) * item
    if args.chunk_rows:
        largest_chunk = max(math.prod((min(args.chunk_rows, s[0]), *s[1:])) for s in shapes.values()) * item
    largest_out = max(math.prod(t.shape) for t in plan(FULL_SIZE)) * 4
    baseline = run_child(
        "import torch, tensorstore, lerobot.policies.pi0_fast.modeling_pi0_fast\n"
        "from tokensteer_policy.convert.openpi import droid_config\n"
        "from tokensteer_policy.convert.verify import expected_shapes\n"
        "from pathlib import Path\n"
        "expected_shapes(droid_config(None, Path('.'), Path('.')), None)\n")
    argv = ["tokensteer", "convert", "openpi", str(src), str(dst), "--dtype", args.out_dtype]
    code, peak, wall, tail = run_child(f"sys.argv = {argv!r}\nrunpy.run_module('tokensteer', run_name='__main__')\n")
    if code != 0:
        print(tail, file=sys.stderr)
        return 1
    result = {
        "disk_dtype": args.disk_dtype, "out_dtype": args.out_dtype, "chunk_rows": args.chunk_rows,
        "parameters_openpi": sum(math.prod(s) for s in shapes.values()),
        "output_gb": PolicyDir(dst).weights.stat().st_size / GB,
        "peak_rss_gb": peak, "convert_wall_s": wall,
        "baseline_rss_gb": baseline[1],
        "bound_gb": baseline[1] + (largest_chunk + 2 * largest_out) / GB,
        "largest_chunk_gb": largest_chunk / GB, "largest_output_tensor_gb": largest_out / GB,
        "model_fp32_gb": sum(math.prod(t.shape) for t in plan(FULL_SIZE)) * 4 / GB,
    }
    print(json.dumps(result, indent=2))
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))
    if not args.keep:
        shutil.rmtree(dst, ignore_errors=True)
        shutil.rmtree(src, ignore_errors=True)
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--root", type=Path, default=Path("/tmp/openpi-full"))
    p.add_argument("--disk-dtype", choices=["bfloat16", "float32"], default="bfloat16")
    p.add_argument("--out-dtype", choices=["float32", "bfloat16"], default="float32")
    p.add_argument("--chunk-rows", type=int, default=None)
    p.add_argument("--keep", action="store_true")
    p.add_argument("--out", type=Path, default=None)
    raise SystemExit(main(Args(**vars(p.parse_args()))))
