"""Episode recording with LeRobot's own dataset writer (v3 format), one dataset per episode.

Each episode is written into `<root>/.incomplete/<episode_id>` and renamed to `<root>/<episode_id>`
only after LeRobot has finalised it, so an episode interrupted by a kill is either complete or
absent, and earlier episodes are never touched. Load one with
`LeRobotDataset(episode_id, root=<root>/<episode_id>)`.

LeRobot's dataset package imports torch; it is imported here lazily, only when recording.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args

import numpy as np
from tokensteer_proto import robot
from tokensteer_proto.messages import Direction

log = logging.getLogger(__name__)

DIRECTIONS = ("none", *get_args(Direction))
"""`steering.direction` is stored as an index into this tuple (the protocol's order; "none": not steered)."""

INCOMPLETE = ".incomplete"


def features(width: int, height: int) -> dict[str, dict[str, Any]]:
    image = {"dtype": "image", "shape": (height, width, 3), "names": ["height", "width", "channels"]}
    joints = [f"joint_{i}" for i in range(1, 8)]
    return {
        "observation.images.exterior": image,
        "observation.images.wrist": dict(image),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": joints + ["gripper"]},
        "observation.joint_velocity": {"dtype": "float32", "shape": (7,), "names": joints},
        "observation.ee_pose": {"dtype": "float32", "shape": (7,), "names": ["x", "y", "z", "qw", "qx", "qy", "qz"]},
        "action": {"dtype": "float32", "shape": (8,), "names": [f"{j}_velocity" for j in joints] + ["gripper"]},
        "hold": {"dtype": "int64", "shape": (1,), "names": None},
        "chunk_step": {"dtype": "int64", "shape": (1,), "names": None},
        "steering.steered": {"dtype": "int64", "shape": (1,), "names": None},
        "steering.window_start": {"dtype": "int64", "shape": (1,), "names": None},
        "steering.window_width": {"dtype": "int64", "shape": (1,), "names": None},
        "steering.direction": {"dtype": "int64", "shape": (1,), "names": None},
        "progress": {"dtype": "float32", "shape": (1,), "names": None},
    }


@dataclass(frozen=True)
class StepRecord:
    """One executed control step: what was observed before it and what was executed."""

    exterior: np.ndarray
    wrist: np.ndarray
    q: np.ndarray
    gripper: float
    qd: np.ndarray
    ee_pose: np.ndarray
    action: np.ndarray
    hold: bool
    chunk_step: int
    steered: bool = False
    window_start: int = 0
    window_width: int = 0
    direction: str | None = None
    progress: float = 0.0


class EpisodeRecorder:
    """Writes one episode; `finish()` publishes it atomically, `abort()` discards it."""

    def __init__(self, root: Path, episode_id: str, fps: int, width: int, height: int) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.root = Path(root)
        self.episode_id = episode_id
        self.final = self.root / episode_id
        if self.final.exists():
            raise FileExistsError(f"episode {episode_id} is already recorded at {self.final}")
        self.tmp = self.root / INCOMPLETE / episode_id
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.parent.mkdir(parents=True, exist_ok=True)
        self.dataset = LeRobotDataset.create(
            repo_id=episode_id, fps=fps, features=features(width, height), root=self.tmp,
            robot_type="franka_panda_2f85_sim", use_videos=False,
        )
        self.frames = 0

    def add(self, rec: StepRecord, instruction: str) -> None:
        self.dataset.add_frame(frame_dict(rec, instruction))
        self.frames += 1

    def finish(self) -> Path | None:
        """Save, finalise and atomically publish the episode; None (and nothing kept) if it has no frames."""
        if self.frames == 0:
            self.abort()
            return None
        self.dataset.save_episode()
        self.dataset.finalize()
        os.replace(self.tmp, self.final)
        return self.final

    def abort(self) -> None:
        """Drop the episode: LeRobot's buffer cleared (best effort, logged when it fails: the
        directory goes either way) and its temporary directory removed, so nothing partial is kept."""
        try:
            self.dataset.clear_episode_buffer()
        except Exception:
            log.warning("could not clear LeRobot's episode buffer of %s; removing the directory anyway", self.tmp,
                        exc_info=True)
        shutil.rmtree(self.tmp, ignore_errors=True)


def frame_dict(rec: StepRecord, instruction: str) -> dict[str, Any]:
    """One LeRobot frame (see `features`) from a step record."""
    return {
        "observation.images.exterior": rec.exterior,
        "observation.images.wrist": rec.wrist,
        "observation.state": robot.state_vector(rec.q, rec.gripper).astype(np.float32),
        "observation.joint_velocity": rec.qd.astype(np.float32),
        "observation.ee_pose": rec.ee_pose.astype(np.float32),
        "action": rec.action.astype(np.float32),
        "hold": np.array([int(rec.hold)]),
        "chunk_step": np.array([rec.chunk_step]),
        "steering.steered": np.array([int(rec.steered)]),
        "steering.window_start": np.array([rec.window_start]),
        "steering.window_width": np.array([rec.window_width]),
        "steering.direction": np.array([DIRECTIONS.index(rec.direction or "none")]),
        "progress": np.array([rec.progress], dtype=np.float32),
        "task": instruction,
    }


def clean_incomplete(root: Path) -> int:
    """Remove episodes left half-written by a crash; returns how many were removed."""
    parent = Path(root) / INCOMPLETE
    if not parent.is_dir():
        return 0
    n = 0
    for child in parent.iterdir():
        shutil.rmtree(child, ignore_errors=True)
        n += 1
    return n


def load_episode(root: Path, episode_id: str):
    """The recorded episode as a LeRobotDataset (offline)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(episode_id, root=Path(root) / episode_id)
