"""What the first w steering tokens fix, for FAST vocabularies of several sizes (docs/embedded-policy.md).

The paper's w = 2 is counted in its tokenizer's tokens. This fits our FAST tokenizer (scale 10) at
each vocabulary size on the label chunks of a collection (quantile-normalised as `train` does),
builds the kinematics steering chunk toward each block from block_bowl start states (1 m/s, as
the window experiment), and reports, per direction, window w and vocabulary: how many of the
chunk's 80 DCT coefficients the first w tokens write, and how many of the 8 DC terms (the whole
direction of motion; coefficients are frequency-major, so the DCs come first).

    uv run python benchmarks/tokenizer_window.py --data runs/demos23 --vocab 512,1024,2048 --seeds 20
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def label_chunks(data: str, horizon: int = 10) -> np.ndarray:
    """(N, H, D) expert label chunks of a collection, without decoding its images."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tokensteer.training.collect import ACTION_KEY
    from tokensteer.training.data import Demos, dataset_roots, parse_sources

    actions, episodes, offset = [], [], 0
    for root, _ in parse_sources(data):
        for shard in dataset_roots(root):
            table = LeRobotDataset("tokensteer/embedded_demos", root=shard).hf_dataset.data
            actions.append(np.asarray(table.column(ACTION_KEY).to_pylist(), dtype=np.float32))
            ep = table.column("episode_index").to_numpy()
            episodes.append(ep + offset)
            offset += int(ep.max()) + 1
    act = np.concatenate(actions)
    z = np.zeros((len(act), 1, 1, 3), np.uint8)
    return Demos(z, z, np.zeros_like(act), act, np.concatenate(episodes), [], []).chunks(horizon)


def coverage(ids: np.ndarray, token_lengths: np.ndarray, w: int, dims: int) -> tuple[int, int]:
    """(coefficients, DC terms) the first `w` of a chunk's FAST ids write."""
    n = int(token_lengths[ids[:w]].sum())
    return n, min(n, dims)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--vocab", default="512,1024,2048")
    ap.add_argument("--windows", default="1,2,4,6")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--fit-chunks", type=int, default=60000)
    ap.add_argument("--policy", default=None, help="also report a trained policy directory's own tokenizer and stats")
    ap.add_argument("--out", default=None, help="write the table as JSON here")
    args = ap.parse_args()

    from tokensteer_kinematics import SteeringSpec
    from tokensteer_kinematics.steering import encode_chunk, steering_chunk
    from tokensteer_policy.steering import TokenCoefficients
    from tokensteer_proto.fast import FastTokenizer
    from tokensteer_proto.messages import NormStats
    from tokensteer_proto.normalize import Normalizer
    from tokensteer_sim.env import SimEnv
    from tokensteer_sim.tasks.blocks import DIRECTIONS

    from tokensteer.training.data import quantile_stats

    chunks = label_chunks(args.data)
    flat = chunks.reshape(-1, chunks.shape[-1])
    q = quantile_stats(flat)
    q["q01"][-1], q["q99"][-1] = 0.0, 1.0
    norm = Normalizer("quantile", NormStats(q01=np.array(q["q01"]), q99=np.array(q["q99"])), flat.shape[1])
    rng = np.random.default_rng(0)
    fit_rows = rng.choice(len(chunks), min(args.fit_chunks, len(chunks)), replace=False)
    norm_chunks = norm.normalize(chunks[fit_rows])

    env = SimEnv("block_bowl", 8, 8, render=False)
    starts = []
    for seed in range(10_000, 10_000 + args.seeds):
        env.reset(seed)
        starts.append((env.physics.arm_state().q.copy(), float(env.physics.gripper_cmd)))

    windows = [int(w) for w in args.windows.split(",")]
    table = []
    candidates = [(f"fitted {v}", norm, lambda v=v: FastTokenizer.fit(norm_chunks, scale=10.0, vocab_size=v))
                  for v in (int(x) for x in args.vocab.split(","))]
    if args.policy:
        from tokensteer_policy.policy_dir import PolicyDir

        policy = PolicyDir(args.policy)
        stats = policy.read_stats()["action"]
        own = Normalizer("quantile", NormStats(q01=np.array(stats["q01"]), q99=np.array(stats["q99"])), flat.shape[1])
        candidates.insert(0, (f"policy {args.policy}", own, lambda: FastTokenizer.load(policy.fast_tokenizer)))
    for name, norm, make in candidates:
        tok = make()
        lengths = TokenCoefficients(tok.token_bytes(), tok.min_token).lengths
        spec = SteeringSpec("analysis", chunks.shape[1], chunks.shape[2], 15.0, norm, tok)
        data_tokens = np.mean([len(tok.encode(np.clip(c, -1, 1))) for c in norm.normalize(chunks[fit_rows[:2000]])])
        for d in DIRECTIONS:
            rows = []
            for qpos, grip in starts:
                chunk, _ = steering_chunk(d, None, 1.0, qpos, grip, spec)
                ids = encode_chunk(chunk, spec)
                rows.append([len(ids)] + [x for w in windows for x in coverage(ids, lengths, w, chunks.shape[2])])
            r = np.mean(rows, axis=0)
            entry = {"tokenizer": name, "vocab": tok.vocab_size, "direction": d, "data_tokens_per_chunk": round(float(data_tokens), 1),
                     "steering_tokens": round(float(r[0]), 1),
                     **{f"w{w}": {"coefficients": round(float(r[1 + 2 * i]), 2), "dc_terms": round(float(r[2 + 2 * i]), 2)}
                        for i, w in enumerate(windows)}}
            table.append(entry)
            print(f"{name} (vocab {tok.vocab_size}) {d:8s} data {data_tokens:5.1f} tok/chunk, steering chunk {r[0]:4.1f} tokens; "
                  + "; ".join(f"w={w}: {r[1 + 2 * i]:4.1f} coeffs, {r[2 + 2 * i]:3.1f}/8 DCs" for i, w in enumerate(windows)), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(table, f, indent=2)


if __name__ == "__main__":
    main()
