"""The task interface (dm_control style) and the registry every task registers into."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Callable, ClassVar

import mujoco
import numpy as np

from ..errors import TaskError
from ..physics import Physics


def path_efficiency(path: list[np.ndarray]) -> tuple[float, float]:
    """(travelled length, straight-line distance / travelled) of a tool path; (0, 0) if it never moved."""
    if len(path) < 2:
        return 0.0, 0.0
    p = np.asarray(path)
    travelled = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    straight = float(np.linalg.norm(p[-1] - p[0]))
    return travelled, (straight / travelled if travelled > 1e-9 else 0.0)


class Task(ABC):
    """One task: builds its objects, places them per seed, and judges success from physics state.

    Lifecycle: `build(spec)` once, then `bind(physics)` after compiling, then per episode
    `initialize_episode(physics, rng, instruction)` and `after_step(physics)` after every control step.
    """

    name: ClassVar[str]
    instructions: ClassVar[tuple[str, ...]]
    """The instructions this task accepts; the first is the default."""
    max_steps: ClassVar[int] = 600

    def __init__(self) -> None:
        self.instruction = self.instructions[0]
        self.ee_path: list[np.ndarray] = []

    @abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's bodies to the scene spec."""

    def bind(self, physics: Physics) -> None:
        """Look up ids in the compiled model."""
        self.physics = physics

    @abstractmethod
    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        """Place the objects for this episode (the robot is already at home)."""

    def choose_instruction(self, rng: np.random.Generator, instruction: str | None) -> str:
        """The episode's instruction: `instruction` if given (must be one this task accepts), else the default."""
        if instruction is None:
            return self.instructions[0]
        if instruction not in self.instructions:
            raise TaskError(f"task {self.name!r} accepts the instructions {list(self.instructions)}, not {instruction!r}")
        return instruction

    def reset(self, physics: Physics, rng: np.random.Generator, instruction: str | None = None) -> None:
        self.instruction = self.choose_instruction(rng, instruction)
        self.ee_path = []
        self.initialize_episode(physics, rng)
        mujoco.mj_forward(physics.model, physics.data)
        physics.settle()
        self.ee_path = [physics.tool_pos]

    def after_step(self, physics: Physics) -> None:
        """Update whatever the task records (called after every control step)."""
        self.ee_path.append(physics.tool_pos)

    @abstractmethod
    def success(self, physics: Physics) -> bool:
        """True when the task is done, judged from physics state only."""

    def progress(self, physics: Physics) -> float:
        """0..1; 1 exactly when successful unless the task counts stages."""
        return 1.0 if self.success(physics) else 0.0

    def info(self) -> dict[str, Any]:
        """Episode facts for experiments (e.g. which block was picked); flat, JSON-able values."""
        return {}

    def layout(self) -> dict[str, float]:
        """Where the episode's objects start (flat `<object>_x`/`_y` keys, m, base frame), for
        figures and simulated users; reported in the `started` event."""
        return {}

    def user_goal(self, physics: Physics) -> tuple[np.ndarray | None, str] | None:
        """Where a person steering this task would push the tool now, and why (None: let the
        policy act), for the simulated user; None from a task that gives no such hint."""
        return None

    def path_metrics(self) -> dict[str, float]:
        """End-effector path length and the paper's path efficiency (its appendix): |end - start| / travelled."""
        length, efficiency = path_efficiency(self.ee_path)
        return {"path_length": length, "path_efficiency": efficiency}

    def summary(self) -> dict[str, Any]:
        """`info()` plus the path metrics."""
        return {**self.info(), **self.path_metrics()}

    @abstractmethod
    def expert(self, physics: Physics, rng: np.random.Generator, **options: Any) -> "Expert":
        """A scripted expert that solves this episode from the current state."""

    # helpers for subclasses -------------------------------------------------------------------
    @staticmethod
    def set_free_pose(physics: Physics, body: str, pos, yaw: float = 0.0, quat=None) -> None:
        jnt = physics.model.body(body).jntadr[0]
        adr = physics.model.jnt_qposadr[jnt]
        q = quat if quat is not None else [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        physics.data.qpos[adr:adr + 7] = np.concatenate([pos, q])
        dof = physics.model.jnt_dofadr[jnt]
        physics.data.qvel[dof:dof + 6] = 0.0

    @staticmethod
    def set_mocap(physics: Physics, body: str, pos, yaw: float = 0.0) -> None:
        mid = physics.model.body(body).mocapid[0]
        physics.data.mocap_pos[mid] = pos
        physics.data.mocap_quat[mid] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]


class Expert(ABC):
    """A scripted policy: one 8-D action per control step."""

    @abstractmethod
    def act(self, physics: Physics) -> np.ndarray:
        """The next action (7 joint velocities in rad/s, gripper 0..1), inside [-1, 1]."""

    @property
    @abstractmethod
    def done(self) -> bool:
        """True once the expert has finished its script."""


_REGISTRY: dict[str, Callable[[], Task]] = {}


def register(cls: type[Task]) -> type[Task]:
    """Class decorator: register a task under `cls.name` (duplicate names are refused)."""
    if cls.name in _REGISTRY:
        raise TaskError(f"task {cls.name!r} is already registered")
    _REGISTRY[cls.name] = cls
    return cls


def make_task(name: str) -> Task:
    """A fresh task by name; an unknown name raises TaskError listing the valid ones."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise TaskError(f"unknown task {name!r}; registered tasks: {sorted(_REGISTRY)}") from None
    return factory()


def task_names() -> list[str]:
    return sorted(_REGISTRY)
