"""The environment: one task's compiled scene, its physics, cameras and the per-step protocol.

`SimEnv(task).reset(seed)` places the task's objects deterministically from the seed;
`step(action)` executes one checked 8-D action for one 15 Hz control period. Rendering never
changes the physics, so a caller renders only the frames it reads (`render=False` otherwise): the
frames it does read are the same, bit for bit (`tests/test_render_on_demand.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .physics import ArmState, Physics
from .scene import build_spec
from .tasks import Expert, Task, make_task


@dataclass(frozen=True)
class Frame:
    """What the robot sees and feels after a step."""

    step: int
    state: ArmState
    exterior: np.ndarray | None
    wrist: np.ndarray | None


class SimEnv:
    """A task's scene. Rendering is optional (experts and physics benchmarks run without it)."""

    def __init__(self, task: str | Task, width: int = 224, height: int = 224, render: bool = True, shadows: bool = False) -> None:
        self.task = make_task(task) if isinstance(task, str) else task
        spec = build_spec(shadows=shadows)
        self.task.build(spec)
        self.model = spec.compile()
        self.physics = Physics(self.model)
        self.task.bind(self.physics)
        self.cameras = None
        if render:
            from .render import Cameras

            self.cameras = Cameras(self.model, width, height, shadows)
        self.step_count = 0
        self.seed = 0
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int, instruction: str | None = None, render: bool = True) -> Frame:
        """Start an episode: robot at home, objects placed from `seed` (raises TaskError on a bad
        instruction); `render=False` returns the frame without images (nobody reads them)."""
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.physics.reset()
        self.task.reset(self.physics, self.rng, instruction)
        self.step_count = 0
        return self.frame(render)

    def step(self, action: np.ndarray | None, hold: bool = False, render: bool = True) -> Frame:
        """One control step; `hold=True` (or action None) holds the arm still; `render=False`
        skips the cameras (a frame without images, for steps nobody records)."""
        self.physics.step(action if action is not None else np.zeros(8), hold=hold or action is None)
        self.step_count += 1
        self.task.after_step(self.physics)
        return self.frame(render)

    def frame(self, render: bool = True) -> Frame:
        ext = wrist = None
        if render and self.cameras is not None:
            ext, wrist = self.cameras.both(self.physics.data)
        return Frame(self.step_count, self.physics.arm_state(), ext, wrist)

    @property
    def instruction(self) -> str:
        return self.task.instruction

    def success(self) -> bool:
        return self.task.success(self.physics)

    def progress(self) -> float:
        return float(self.task.progress(self.physics))

    def info(self) -> dict[str, Any]:
        """The task's episode facts and the end-effector path metrics."""
        return self.task.summary()

    def expert(self, **options: Any) -> Expert:
        return self.task.expert(self.physics, self.rng, **options)

    def close(self) -> None:
        if self.cameras is not None:
            self.cameras.close()
            self.cameras = None

    def __enter__(self) -> "SimEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_expert(env: SimEnv, seed: int, max_steps: int | None = None, instruction: str | None = None, **options: Any) -> tuple[bool, int]:
    """Run the task's expert for one episode without rendering; (success, steps)."""
    env.reset(seed, instruction)
    expert = env.expert(**options)
    limit = max_steps or env.task.max_steps
    for _ in range(limit):
        env.physics.step(expert.act(env.physics))
        env.step_count += 1
        env.task.after_step(env.physics)
        if env.success():
            return True, env.step_count
        if expert.done:
            # let things settle a moment after the script ends
            for _ in range(10):
                env.step(None)
                if env.success():
                    return True, env.step_count
            return False, env.step_count
    return False, env.step_count
