"""A recorded LeRobotDataset -> in-memory arrays and (H, D) action chunks for training.

Images are decoded once from the dataset's PNG frames. The chunk at frame t is the expert labels
t .. t+H-1 of its episode; past the episode's end it is padded with a *hold* (zero joint velocity,
the last gripper command), which is what the robot should do after success.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .collect import ACTION_KEY, EPISODES_FILE, IMAGE_KEYS, STATE_KEY


@dataclass
class Demos:
    """Every frame of a dataset, in memory."""

    exterior: np.ndarray
    """(N, S, S, 3) uint8."""
    wrist: np.ndarray
    state: np.ndarray
    """(N, 8) float32: joint positions + gripper closure."""
    action: np.ndarray
    """(N, 8) float32: the expert's label."""
    episode: np.ndarray
    """(N,) episode index."""
    instruction: list[str]
    """Per frame."""
    episodes: list[dict]
    """Per episode: task, seed, picked block, ... (the collector's sidecar file)."""

    def __len__(self) -> int:
        return len(self.action)

    def chunks(self, horizon: int) -> np.ndarray:
        """(N, H, D) label chunks, hold-padded at episode ends."""
        n, d = self.action.shape
        out = np.empty((n, horizon, d), dtype=np.float32)
        starts = np.flatnonzero(np.r_[True, self.episode[1:] != self.episode[:-1]])
        ends = np.r_[starts[1:], n]
        for s, e in zip(starts, ends):
            act = self.action[s:e]
            hold = np.zeros((horizon, d), dtype=np.float32)
            hold[:, -1] = act[-1, -1]
            padded = np.concatenate([act, hold])
            for k in range(horizon):
                out[s:e, k] = padded[k:k + (e - s)]
        return out


def _png_column(table, key: str) -> np.ndarray:
    from PIL import Image

    col = table.column(key).combine_chunks()
    data = col.field("bytes").to_pylist()
    return np.stack([np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in data])


def load_demos(root: str | Path, repo_id: str = "tokensteer/embedded_demos") -> Demos:
    """Read a dataset written by `collect` through LeRobot's own reader; `root` may list several
    dataset directories separated by commas (their episodes are concatenated)."""
    roots = [r.strip() for r in str(root).split(",") if r.strip()]
    if len(roots) > 1:
        parts = [load_demos(r, repo_id) for r in roots]
        offsets = np.cumsum([0] + [int(p.episode.max()) + 1 for p in parts[:-1]])
        eps = []
        for p, off in zip(parts, offsets):
            eps += [{**e, "episode_index": int(e["episode_index"]) + int(off)} for e in p.episodes]
        return Demos(
            exterior=np.concatenate([p.exterior for p in parts]), wrist=np.concatenate([p.wrist for p in parts]),
            state=np.concatenate([p.state for p in parts]), action=np.concatenate([p.action for p in parts]),
            episode=np.concatenate([p.episode + off for p, off in zip(parts, offsets)]),
            instruction=sum((p.instruction for p in parts), []), episodes=eps,
        )
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    table = ds.hf_dataset.data
    tasks = {int(i): str(name) for name, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])}
    task_index = table.column("task_index").to_numpy()
    side = Path(root) / EPISODES_FILE
    episodes = [json.loads(line) for line in side.read_text().splitlines() if line.strip()] if side.is_file() else []
    return Demos(
        exterior=_png_column(table, IMAGE_KEYS[0]),
        wrist=_png_column(table, IMAGE_KEYS[1]),
        state=np.asarray(table.column(STATE_KEY).to_pylist(), dtype=np.float32),
        action=np.asarray(table.column(ACTION_KEY).to_pylist(), dtype=np.float32),
        episode=table.column("episode_index").to_numpy(),
        instruction=[tasks[int(i)] for i in task_index],
        episodes=episodes,
    )


def quantile_stats(x: np.ndarray) -> dict[str, list[float]]:
    """q01/q99 (plus mean/std/min/max for reference) per dimension."""
    return {
        "q01": np.quantile(x, 0.01, axis=0).tolist(),
        "q99": np.quantile(x, 0.99, axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
    }
