"""Decode-time and validity benchmarks shared by `bench_decode.py` (CPU) and `bench_decode_gpu.py` (CUDA).

Timing compares, on the same model in the same run, a Token Steering decode (training layout,
grammar constraint on, window [0, w)) with LeRobot 0.6.1's own `sample_actions_fast_kv_cache`
asked for the same number of tokens (a random model rarely emits the end marker, so LeRobot would
otherwise run to its 256-step limit). Ratios below 1 mean TS is cheaper.
"""

from __future__ import annotations

import statistics
import time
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
