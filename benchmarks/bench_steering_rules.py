"""Fixed vs soft vs adaptive steering on a trained policy, with the paper's window protocol.

block_bowl, 1 m/s toward one of the four blocks for the first second, b = 0, greedy, execute 4, 300
steps an episode (as the injection-window sweep in docs/embedded-policy.md), in process through `tokensteer eval`'s runner (src/tokensteer/training/evaluate.py). One command:

    MUJOCO_GL=egl OMP_NUM_THREADS=1 uv run python benchmarks/bench_steering_rules.py \\
        --seeds 20 --budget-min 90 --out runs/steering-rules [--checkpoint DIR] [--settings fixed@2 adaptive@6 ...]

Each setting is `RULE@W` (RULE in SteeringRule's text form). Every setting runs the same seeds (10000 + s,
as `tokensteer eval`) and directions, round-robin, so a run cut short by the time budget still compares
like with like (the summary counts only the trials every setting has run); `--out` keeps one JSON line
per episode and a rerun with the same `--out` resumes. Per setting: SIR (picked the steered block), success with the steered block, MPE (the paper's: straight over
travelled tool path to the lift, successful trials), overshoot (cm past the steered block along the
steering direction, before the lift), tokens forced per steered chunk, and SIR per direction.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

DEFAULT_SETTINGS = ("fixed@1", "fixed@2", "fixed@6", "soft:beta=2,sigma=4@6", "adaptive@6")
DIRECTIONS = ("forward", "back", "left", "right")


@dataclass
class Args:
    checkpoint: Path | None  # policy directory (checkpoint/, text_tokenizer/, fast_tokenizer/); default: the embedded one
    settings: list[str]  # RULE@W, e.g. fixed@2 soft:beta=4,sigma=4@6 adaptive:tau=0.5@6
    seeds: int  # seeds per direction
    budget_min: float  # stop starting episodes after this many minutes
    execute: int  # actions executed per chunk
    max_steps: int  # control steps per episode (300: the injection-window sweep of docs/embedded-policy.md)
    out: Path | None  # episodes.jsonl + summary.json + table.md here (resumes)


def parse_setting(text: str) -> tuple[str, int]:
    rule, _, w = text.rpartition("@")
    if not rule or not w.isdigit():
        raise SystemExit(f"setting {text!r}: expected RULE@W, e.g. fixed@2 or soft:beta=4@6")
    return rule, int(w)


def summarise(rows: list[dict], settings: list[str] | None = None) -> dict:
    """Per setting (default: every setting in `rows`), over the (seed, direction) trials all of them have run."""
    import numpy as np

    settings = settings or list(dict.fromkeys(r["setting"] for r in rows))
    rows = [r for r in rows if r["setting"] in settings]
    if not rows:
        return {}
    trials = set.intersection(*({(r["seed"], r["steer"]) for r in rows if r["setting"] == s} for s in settings))
    out = {}
    for setting in settings:
        rs = [r for r in rows if r["setting"] == setting and (r["seed"], r["steer"]) in trials]
        won = [r for r in rs if r["success"] and r["picked_direction"] == r["steer"]]
        mpe = [r["pick_path_efficiency"] for r in rs if r["success"] and r.get("pick_path_efficiency")]
        shoot = [r["overshoot"] for r in rs if r.get("overshoot") is not None]
        out[setting] = {
            "episodes": len(rs),
            "SIR": sum(r["picked_direction"] == r["steer"] for r in rs) / len(rs),
            "steered_success": len(won) / len(rs),
            "MPE": float(np.mean(mpe)) if mpe else None,
            "overshoot_cm": 100 * float(np.mean(shoot)) if shoot else None,
            "forced_per_chunk": sum(r["steered_tokens"] for r in rs) / max(1, sum(r["steered_chunks"] for r in rs)),
            "SIR_by_direction": {d: (sum(r["picked_direction"] == d for r in rs if r["steer"] == d) /
                                     max(1, sum(r["steer"] == d for r in rs))) for d in DIRECTIONS},
            "decode_ms_median": float(np.median([ms for r in rs for ms in r["decode_ms"]])),
        }
    return out


def table(summary: dict) -> str:
    lines = ["| setting | episodes | SIR | steered success | MPE | overshoot (cm) | forced / steered chunk | "
             "SIR fwd / back / left / right | decode ms |", "|---|---|---|---|---|---|---|---|---|"]
    for name, g in summary.items():
        by = " / ".join(f"{g['SIR_by_direction'][d]:.2f}" for d in DIRECTIONS)
        mpe = "–" if g["MPE"] is None else f"{g['MPE']:.3f}"
        shoot = "–" if g["overshoot_cm"] is None else f"{g['overshoot_cm']:.1f}"
        lines.append(f"| {name} | {g['episodes']} | {g['SIR']:.2f} | {g['steered_success']:.2f} | {mpe} | {shoot} | "
                     f"{g['forced_per_chunk']:.2f} | {by} | {g['decode_ms_median']:.0f} |")
    return "\n".join(lines)


def main(args: Args) -> dict:
    from tokensteer.training.evaluate import EvalConfig, Runner
    from tokensteer_policy.policy_dir import PolicyDir

    settings = {s: parse_setting(s) for s in args.settings}
    rows: list[dict] = []
    log = None
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / "episodes.jsonl"
        if path.is_file():
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        log = path.open("a")
    rows = [r for r in rows if r.get("max_steps", args.max_steps) == args.max_steps and r.get("execute", args.execute) == args.execute]
    done = {(r["setting"], r["seed"], r["steer"]) for r in rows}
    runners: dict[str, Runner] = {}
    t0 = time.monotonic()
    todo = [(s, 10_000 + seed, d) for seed in range(args.seeds) for d in DIRECTIONS for s in settings]
    for setting, seed, direction in todo:
        if (setting, seed, direction) in done:
            continue
        if time.monotonic() - t0 > args.budget_min * 60:
            print(f"[rules] time budget of {args.budget_min} min spent: stopping before {setting} seed {seed} {direction}")
            break
        rule, w = settings[setting]
        if setting not in runners:
            runners[setting] = Runner(EvalConfig(checkpoint=args.checkpoint or PolicyDir.embedded().root, tasks=(), seeds=0,
                                                 execute=args.execute, max_steps=args.max_steps, w=w, b=0, rule=rule,
                                                 magnitude=1.0, steer_s=1.0))
        r = runners[setting].episode("block_bowl", seed, None, direction)
        r = {"setting": setting, "max_steps": args.max_steps, "execute": args.execute,
             **{k: v for k, v in r.items() if k != "tokens"}}
        rows.append(r)
        if log:
            log.write(json.dumps(r) + "\n")
            log.flush()
        print(f"[rules] {len(rows)} {setting} seed {seed} {direction} -> {r['mode']} picked {r['picked_direction']} "
              f"forced {r['steered_tokens']}/{r['steered_chunks']} chunks ({time.monotonic() - t0:.0f} s)", flush=True)
    summary = summarise(rows, list(settings))
    print(table(summary))
    if args.out:
        log.close()
        (args.out / "summary.json").write_text(json.dumps({"settings": args.settings, "seeds": args.seeds, "execute": args.execute,
                                                          "max_steps": args.max_steps, "results": summary}, indent=2))
        (args.out / "table.md").write_text(table(summary) + "\n")
    return summary


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS))
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--budget-min", type=float, default=90.0)
    p.add_argument("--execute", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--out", type=Path, default=None)
    main(Args(**vars(p.parse_args())))
