"""Record scripted-expert demonstrations as one LeRobotDataset (v3) for training the embedded policy.

    uv run python services/sim/record_experts.py --task block_bowl --episodes 100 --root data/block_bowl --size 64

Each episode: reset(seed), the task's expert acting closed loop at 15 Hz, both cameras rendered
before every action. Only successful episodes are kept (failures are counted and skipped).
For block_bowl the expert picks a block at random per seed (the ambiguous instruction).
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import numpy as np

from tokensteer_proto.robot import CONTROL_HZ
from tokensteer_sim.env import SimEnv
from tokensteer_sim.recorder import StepRecord, features, frame_dict


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="block_bowl")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--root", type=Path, required=True, help="dataset directory (must not exist)")
    parser.add_argument("--repo-id", default=None, help="dataset repo id (default: the task name)")
    parser.add_argument("--size", type=int, default=224, help="square camera resolution")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(repo_id=args.repo_id or args.task, fps=int(CONTROL_HZ), features=features(args.size, args.size),
                               root=args.root, robot_type="franka_panda_2f85_sim", use_videos=False)
    env = SimEnv(args.task, width=args.size, height=args.size)
    kept = failed = 0
    t0 = time.perf_counter()
    for seed in range(args.first_seed, args.first_seed + args.episodes):
        frame = env.reset(seed)
        expert = env.expert()
        ok = False
        for _ in range(env.task.max_steps):
            action = np.asarray(expert.act(env.physics))
            s = frame.state
            ds.add_frame(frame_dict(StepRecord(frame.exterior, frame.wrist, s.q, s.gripper, s.qd, np.r_[s.ee_pos, s.ee_quat],
                                               action, False, 0, progress=env.progress()), env.instruction))
            frame = env.step(action)
            if env.success():
                ok = True
                break
        if ok:
            ds.save_episode()
            kept += 1
        else:
            ds.clear_episode_buffer()
            failed += 1
    ds.finalize()
    print(f"{args.task}: kept {kept}, failed {failed}, {time.perf_counter() - t0:.1f} s -> {args.root}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
