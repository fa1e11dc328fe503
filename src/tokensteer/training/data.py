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

from .collect import ACTION_KEY, EPISODES_FILE, IMAGE_KEYS, STATE_KEY, dataset_roots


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


def _decode_png_column(table, key: str, rows: np.ndarray, out: np.ndarray) -> None:
    """Decode one PNG image column's `rows` straight into `out` (no intermediate stack: datasets of
    hundreds of thousands of frames must fit in memory once, not twice)."""
    from PIL import Image

    col = table.column(key).combine_chunks().field("bytes")
    for i, row in enumerate(rows):
        out[i] = np.asarray(Image.open(io.BytesIO(col[int(row)].as_py())).convert("RGB"))


def _vectors(ds, table, key: str, rows: np.ndarray) -> np.ndarray:
    """(len(rows), D) float32 of a vector feature, D as the dataset declares it."""
    size = ds.meta.features[key]["shape"][0]
    return np.asarray(table.column(key).take(rows).to_pylist(), dtype=np.float32).reshape(-1, size)


def _sidecar(root: Path) -> list[dict]:
    side = root / EPISODES_FILE
    return [json.loads(line) for line in side.read_text().splitlines() if line.strip()] if side.is_file() else []


def parse_sources(root: str | Path) -> list[tuple[Path, tuple[str, ...] | None]]:
    """`DIR[:task+task...],...` -> [(DIR, tasks or None)]: several datasets, each optionally limited
    to some of its tasks (e.g. `runs/a,runs/b:drawer+sponge_swap`)."""
    sources = []
    for entry in (e.strip() for e in str(root).split(",")):
        if not entry:
            continue
        path, sep, only = entry.rpartition(":")
        if sep and path and only and all(t.replace("_", "").isalnum() for t in only.split("+")):
            sources.append((Path(path), tuple(only.split("+"))))
        else:
            sources.append((Path(entry), None))
    return sources


def load_demos(root: str | Path, repo_id: str = "tokensteer/embedded_demos", tasks: tuple[str, ...] | None = None) -> Demos:
    """Read datasets written by `collect` through LeRobot's own reader; `root` may list several
    dataset or collection directories separated by commas (their episodes are concatenated, renumbered), each
    optionally followed by `:task+task` to keep only those of its tasks (see `parse_sources`).
    With `tasks`, only those tasks' episodes are kept from every dataset (by the collector's
    sidecar file)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    sources = [(d, only) for r, only in parse_sources(root) for d in dataset_roots(r)]
    roots = [r for r, _ in sources]
    datasets = [LeRobotDataset(repo_id, root=r) for r in roots]
    tables = [ds.hf_dataset.data for ds in datasets]
    sidecars = [_sidecar(r) for r in roots]
    wanted_tasks = [_intersect(tasks, only) for _, only in sources]
    if any(w is not None and not side for w, side in zip(wanted_tasks, sidecars)):
        raise ValueError(f"filtering by task needs the dataset's {EPISODES_FILE}")
    keep_rows = []
    for table, side, wanted_task in zip(tables, sidecars, wanted_tasks):
        ep = table.column("episode_index").to_numpy()
        if wanted_task is None:
            keep_rows.append(np.arange(len(ep)))
        else:
            wanted = [int(e["episode_index"]) for e in side if e["task"] in wanted_task]
            keep_rows.append(np.flatnonzero(np.isin(ep, wanted)))
    n = sum(len(k) for k in keep_rows)
    size = datasets[0].meta.features[IMAGE_KEYS[0]]["shape"][0]
    exterior = np.empty((n, size, size, 3), dtype=np.uint8)
    wrist = np.empty_like(exterior)
    state, action, episode, instruction, episodes = [], [], [], [], []
    row, offset = 0, 0
    for ds, table, side, rows in zip(datasets, tables, sidecars, keep_rows):
        out = slice(row, row + len(rows))
        _decode_png_column(table, IMAGE_KEYS[0], rows, exterior[out])
        _decode_png_column(table, IMAGE_KEYS[1], rows, wrist[out])
        state.append(_vectors(ds, table, STATE_KEY, rows))
        action.append(_vectors(ds, table, ACTION_KEY, rows))
        ep = table.column("episode_index").to_numpy()
        episode.append(ep[rows] + offset)
        names = {int(i): str(name) for name, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])}
        instruction += [names[int(i)] for i in table.column("task_index").to_numpy()[rows]]
        kept = set(ep[rows].tolist())
        episodes += [{**e, "episode_index": int(e["episode_index"]) + offset} for e in side if int(e["episode_index"]) in kept]
        row += len(rows)
        offset += int(ep.max()) + 1
    return Demos(exterior=exterior, wrist=wrist, state=np.concatenate(state), action=np.concatenate(action),
                 episode=np.concatenate(episode), instruction=instruction, episodes=episodes)


def _intersect(a: tuple[str, ...] | None, b: tuple[str, ...] | None) -> tuple[str, ...] | None:
    if a is None or b is None:
        return a if b is None else b
    return tuple(t for t in a if t in b)


def quantile_stats(x: np.ndarray, gripper: int | None = None) -> dict[str, list[float]]:
    """`tokensteer_proto.normalize.quantile_stats` as JSON lists (what stats.json holds)."""
    from tokensteer_proto.normalize import quantile_stats as stats

    return {k: v.tolist() for k, v in stats(x, gripper=gripper).items()}
