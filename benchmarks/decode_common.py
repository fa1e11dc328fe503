"""Decode-time and validity benchmarks shared by `bench_decode.py` (CPU) and `bench_decode_gpu.py` (CUDA).

Timing compares, on the same model in the same run, a Token Steering decode (training layout,
grammar constraint on, window [0, w)) with LeRobot 0.6.1's own `sample_actions_fast_kv_cache`
asked for the same number of tokens (a random model rarely emits the end marker, so LeRobot would
otherwise run to its 256-step limit). Ratios below 1 mean TS is cheaper.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from tokensteer_policy.action_codec import ActionCodec
from tokensteer_policy.decoder import Sampling, decode
from tokensteer_policy.grammar import FastGrammar
from tokensteer_policy.lerobot_backend import Pi0FastModel


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timing(model: Pi0FastModel, grammar: FastGrammar, observations: Sequence[Any], steering: Callable[[int], list[int]],
           widths: Sequence[int] = (0, 2, 4, 6), max_len: int = 256, repeats: int = 3) -> dict:
    """Median over observations of the chunk decode time (best of `repeats`, to shed noise from a
    shared machine) of TS per w and of LeRobot for the same token count, and of their ratios."""
    dev = model.device
    rows: dict[int, dict[str, list[float]]] = {w: {"ts": [], "lerobot": [], "tokens": [], "passes": [], "deferred": []}
                                               for w in widths}
    prepared = [model.prepare(o) for o in observations]
    # warm up both paths
    decode(model, prepared[0], steering(0), b=0, w=max(widths), constraint=grammar, max_len=max_len)
    model.lerobot_decode(prepared[0], 8)
    for i, p in enumerate(prepared):
        ids = steering(i)
        for w in widths:
            best_ts = best_lr = float("inf")
            for _ in range(repeats):
                _sync(dev)
                t0 = time.perf_counter()
                r = decode(model, p, ids, b=0, w=w, constraint=grammar, max_len=max_len)
                _sync(dev)
                best_ts = min(best_ts, time.perf_counter() - t0)
                n = len(r.prefix_ids) + len(r.text_ids)
                _sync(dev)
                t0 = time.perf_counter()
                model.lerobot_decode(p, n)
                _sync(dev)
                best_lr = min(best_lr, time.perf_counter() - t0)
            rows[w]["ts"].append(best_ts * 1e3)
            rows[w]["lerobot"].append(best_lr * 1e3)
            rows[w]["tokens"].append(float(n))
            rows[w]["passes"].append(float(r.forward_passes + r.deferred_passes))
            rows[w]["deferred"].append(float(r.deferred_passes))
    out = {}
    for w, d in rows.items():
        ratio = [a / b for a, b in zip(d["ts"], d["lerobot"])]
        out[f"w={w}"] = {
            "ts_ms_median": statistics.median(d["ts"]),
            "lerobot_ms_median": statistics.median(d["lerobot"]),
            "ratio_median": statistics.median(ratio),
            "tokens_median": statistics.median(d["tokens"]),
            "forward_passes_median": statistics.median(d["passes"]),
            "deferred_passes_median": statistics.median(d["deferred"]),
            "runs": len(ratio),
        }
    return out


def malformed_rate(model: Pi0FastModel, codec: ActionCodec, grammar: FastGrammar, observations: Sequence[Any],
                   seeds: Sequence[int] = (0, 1), temperature: float = 1.0, max_len: int = 256) -> dict:
    """Fraction of decodes that are not a strict H x D chunk, with and without the constraint."""
    out: dict[str, Any] = {}
    variants = (("unconstrained, free prefix (as LeRobot)", None, False),
                ("unconstrained, forced prefix", None, True),
                ("constrained", grammar, True))
    for name, g, force in variants:
        reasons: dict[str, int] = {}
        n = bad = 0
        for o in observations:
            p = model.prepare(o)
            for mode in ["greedy", *[f"sample{s}" for s in seeds]]:
                s = Sampling() if mode == "greedy" else Sampling(mode="sample", temperature=temperature, seed=int(mode[6:]))
                r = decode(model, p, sampling=s, constraint=g, force_prefix=force, max_len=max_len)
                ok, why = r.well_formed
                d = codec.decode(r.action_fast_ids) if ok else None
                valid = ok and d.valid
                n += 1
                if not valid:
                    bad += 1
                    key = (why if not ok else d.reason).split(",")[0]
                    key = "wrong coefficient count" if key.startswith("decodes to") else key
                    reasons[key] = reasons.get(key, 0) + 1
        out[name] = {"decodes": n, "malformed": bad, "rate": bad / max(1, n), "reasons": reasons}
    return out


def format_table(t: dict) -> str:
    lines = ["| w | TS ms (median) | LeRobot ms, same tokens (median) | TS / LeRobot | tokens | TS forward passes "
             "(of which after the chunk) |", "|---|---|---|---|---|---|"]
    for k, v in t.items():
        lines.append(f"| {k[2:]} | {v['ts_ms_median']:.1f} | {v['lerobot_ms_median']:.1f} | {v['ratio_median']:.3f} | "
                     f"{v['tokens_median']:.0f} | {v['forward_passes_median']:.0f} ({v['deferred_passes_median']:.0f}) |")
    return "\n".join(lines)


def steering_from(fast_tokenizer: Any, horizon: int, dim: int) -> Callable[[int], list[int]]:
    """Steering ids for run i: a constant random normalised velocity over the horizon, FAST-encoded."""
    def make(i: int) -> list[int]:
        v = np.random.default_rng(1000 + i).uniform(-0.6, 0.6, dim)
        return fast_tokenizer.encode(np.tile(v, (horizon, 1))).tolist()
    return make


def batch_throughput(model: Pi0FastModel, grammar: FastGrammar, observations: Sequence[Any], steering: Callable[[int], list[int]],
                     batches: Sequence[int] = (1, 4, 16, 64), max_len: int = 256, repeats: int = 2,
                     clock: Callable[[], float] = time.perf_counter) -> dict:
    """Chunks per second of the batched decoder (`batch.decode_batch`) at each batch size B, beside
    the same B decodes one at a time, in the same run: rows steered with w = 0, 2, 4, 6 in turn
    (b = 0), constrained, greedy; best of `repeats`. `clock` is the timer (the process's CPU time on
    a shared CPU, the wall clock on a GPU, which is synchronised around each measurement)."""
    from tokensteer_policy.batch import decode_batch
    from tokensteer_policy.decoder import DecodeRequest, decode_request

    dev = model.device
    widths = (0, 2, 4, 6)
    out: dict[str, Any] = {}
    for b in batches:
        reqs = [DecodeRequest(observations[i % len(observations)], steering(i), b=0, w=widths[i % 4], max_len=max_len,
                              constraint=grammar) for i in range(b)]
        decode_batch(model, reqs[: min(b, 2)])  # warm-up at this shape
        best_batch = best_alone = float("inf")
        for _ in range(repeats):
            _sync(dev)
            t0 = clock()
            batched = decode_batch(model, reqs)
            _sync(dev)
            best_batch = min(best_batch, clock() - t0)
            t0 = clock()
            alone = [decode_request(model, r) for r in reqs]
            _sync(dev)
            best_alone = min(best_alone, clock() - t0)
        same = sum(x.text_ids == y.text_ids for x, y in zip(batched, alone))
        out[f"B={b}"] = {"batch_s": best_batch, "alone_s": best_alone, "chunks_per_s_batch": b / best_batch,
                         "chunks_per_s_alone": b / best_alone, "speedup": best_alone / best_batch,
                         "tokens_mean": float(np.mean([len(r.text_ids) for r in batched])), "rows_identical": f"{same}/{b}"}
    return out


def format_batch_table(t: dict) -> str:
    lines = ["| B | chunks/s batched | chunks/s one at a time | batched / one at a time | tokens a chunk (mean) | rows identical |",
             "|---|---|---|---|---|---|"]
    for k, v in t.items():
        lines.append(f"| {k[2:]} | {v['chunks_per_s_batch']:.1f} | {v['chunks_per_s_alone']:.1f} | {v['speedup']:.2f}x | "
                     f"{v['tokens_mean']:.1f} | {v['rows_identical']} |")
    return "\n".join(lines)


def random_pi0fast(tiny_cpu: bool, dtype: str = "bfloat16") -> tuple[Pi0FastModel, ActionCodec, FastGrammar, Any, dict]:
    """A randomly initialised π0-FAST: full size (PaliGemma gemma_2b, SigLIP So400m, vocab 257152,
    224 px) on CUDA, or with `tiny_cpu` the tiny architecture on CPU (to check a GPU script). Its own
    tokenizers (a 257152-entry word-level text tokenizer in PaliGemma's id layout, a FAST processor
    fitted on random chunks): nothing is downloaded. Returns (model, codec, grammar, FAST tokenizer,
    facts: device, dtype, parameters, build_s, image_side)."""
    import tempfile
    from pathlib import Path

    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy

    from tokensteer_policy.tiny import TinyArch, architecture, build_text_tokenizer, random_chunks, tiny_config
    from tokensteer_proto.fast import FastTokenizer
    from tokensteer_proto.messages import NormStats
    from tokensteer_proto.normalize import Normalizer

    device = "cpu" if tiny_cpu else "cuda"
    arch = TinyArch() if tiny_cpu else None
    vocab = arch.vocab_size if arch else 257152
    root = Path(tempfile.mkdtemp(prefix="gpu-bench-"))
    t0 = time.perf_counter()
    fast = FastTokenizer.fit(random_chunks(2000, 10, 8, seed=0), scale=10.0, vocab_size=1024)
    fast_dir = fast.save(root / "fast")
    text_dir = build_text_tokenizer(root / "text", vocab, fast.vocab_size)
    cfg = tiny_config(arch, text_dir, fast_dir, variant="gemma_2b" if arch is None else "gemma_300m",
                      dtype="float32" if tiny_cpu else dtype, device=device)
    cfg.max_action_tokens = cfg.max_decoding_steps = 256
    torch.manual_seed(0)
    with architecture(arch), torch.device(device):
        policy = PI0FastPolicy(cfg)
    policy.eval()
    model = Pi0FastModel(policy, layout="training", state_q01=np.full(8, -3.0), state_q99=np.full(8, 3.0))
    codec = ActionCodec(policy.action_tokenizer, 10, 8, Normalizer("identity", NormStats(), 8))
    info = {"device": torch.cuda.get_device_name(0) if device == "cuda" else "cpu", "dtype": cfg.dtype,
            "parameters": sum(p.numel() for p in policy.parameters()), "build_s": time.perf_counter() - t0,
            "image_side": 224 if arch is None else arch.image_size}
    return model, codec, codec.grammar(), fast, info


def cuda_missing(script: str, tiny_cpu: bool) -> bool:
    """True (said on stderr) when a GPU benchmark finds no CUDA and was not asked (`--tiny-cpu`) to check itself on CPU."""
    if tiny_cpu or torch.cuda.is_available():
        return False
    print(f"{script}: CUDA is not available; this benchmark needs a GPU (--tiny-cpu checks the script on CPU).", file=sys.stderr)
    return True


def report(result: dict, table: str, out: Path | None, name: str, bulky: Sequence[str] = ("timing", "validity")) -> None:
    """Print a GPU benchmark's facts (the result less its `bulky` parts) and its table, and write the
    whole result as JSON to `out`, else to $OUT/`name` when $OUT is set (the device tool's)."""
    print(json.dumps({k: v for k, v in result.items() if k not in bulky}))
    print(table)
    out = out or (Path(os.environ["OUT"]) / name if os.environ.get("OUT") else None)
    if out:
        out.write_text(json.dumps(result, indent=2))
