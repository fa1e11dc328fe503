"""Typed settings of the sim service (env `TOKENSTEER_<FIELD>`, e.g. `TOKENSTEER_REAL_TIME=false`)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, model_validator
from tokensteer_proto.messages import PolicySpec
from tokensteer_proto.settings import ServiceSettings


DEFAULT_IMAGE_SIDE = 224
DEFAULT_EXECUTE_STEPS = 8


class SimSettings(ServiceSettings):
    """Settings of the sim service."""

    width: int | None = Field(default=None, ge=8, le=512)
    """Camera image width (pixels). Default: the size the policy's spec says it was trained at
    (64 for the embedded policy, 224 for pi0-FAST), else `DEFAULT_IMAGE_SIDE`."""
    height: int | None = Field(default=None, ge=8, le=512)
    """Camera image height (pixels); default as for `width`."""
    shadows: bool = False
    """Render shadows (costs ~40 ms a frame on CPU)."""
    real_time: bool = True
    """True: 15 Hz on the wall clock, like the robot. False: as fast as possible (the policy's latency costs no sim time)."""
    execute_steps: int | None = Field(default=None, ge=1, le=64)
    """Actions of each chunk executed open loop before the next query. Default: what the policy's
    spec asks for (the embedded policy: 4), else `DEFAULT_EXECUTE_STEPS` (DROID: 8 of 10)."""
    chunk_timeout_s: float = Field(default=0.5, gt=0.0, le=30.0)
    """Deadline for the policy's chunk, from when the observation is sent; past it the arm holds."""
    lockstep: bool = False
    """Sim time waits for the policy: no step is taken while a chunk is on its way (the deadline is
    `lockstep_timeout_s`), and after every step each of `clock_followers` catches up with the new
    sim time before the sim goes on. A seed then gives the same episode at 15 Hz wall clock, as fast
    as possible, or in-process (`tokensteer eval`). For experiments; run the others with `use_sim_time`."""
    lockstep_timeout_s: float = Field(default=30.0, gt=0.0, le=600.0)
    """Lockstep: wall-clock deadline for a chunk (past it the arm holds a step and asks again)."""
    clock_followers: list[str] = Field(default_factory=lambda: ["intent", "kinematics"])
    """Lockstep: services to sync at every step, in pipeline order (an absent one is skipped)."""
    max_steps: int | None = Field(default=None, ge=1, le=100_000)
    """Episode timeout in control steps when the start command does not set one; None: each task's
    own limit (`Task.max_steps`: 600 for the block tasks, 900 for drawer and sponge_swap), the one
    `tokensteer eval` judges by."""
    record: bool = False
    """Write every episode as a LeRobotDataset under `record_root`."""
    record_root: Path = Path("recordings")
    """Where recorded episodes go: `<record_root>/<episode_id>/`."""
    stop_on_success: bool = True
    """End the episode as soon as the task's success detector fires."""
    policy_spec_timeout_s: float = Field(default=0.3, ge=0.0, le=10.0)
    """At each start, ask `policy/spec` (this long) and refuse a policy whose action space is not ours; 0 skips."""
    render_check_timeout_s: float = Field(default=60.0, gt=0.0, le=600.0)
    """At start, rendering one test frame must finish within this (s); else the sim exits non-zero."""
    tick_hz: float = Field(default=200.0, ge=20.0, le=2000.0)
    """How often the robot loop checks its schedule, replies and deadlines."""
    interrupt_on_steering: bool = False
    """Interactive steering: when the steering command starts, changes direction or is released,
    drop the rest of the open-loop chunk and ask the policy at once (the fresh chunk's first action
    runs as soon as it arrives). Off: the paper's chunk boundary (the experiments keep it)."""
    view_hz: float = Field(default=5.0, ge=0.0, le=30.0)
    """Rate of the SceneState and CameraFrames published for viewers while an episode runs; 0: none.
    The camera images are rendered only while someone subscribes to them (`Service.watched`)."""
    view_size: int | None = Field(default=None, ge=8, le=512)
    """Side of the images published for viewers. Default: the policy's camera images (no extra
    rendering); another size renders them separately (~8 ms a pair at 192 on CPU)."""

    def camera_size(self, spec: PolicySpec | None) -> tuple[int, int]:
        """(width, height) to render at: these settings, else the policy's training size, else the default."""
        h, w = spec.image_size if spec is not None and spec.image_size else (DEFAULT_IMAGE_SIDE, DEFAULT_IMAGE_SIDE)
        return self.width or w, self.height or h

    @property
    def chunk_deadline_s(self) -> float:
        """How long a chunk may take (wall clock) before the arm holds."""
        return self.lockstep_timeout_s if self.lockstep else self.chunk_timeout_s

    def execute_for(self, spec: PolicySpec | None) -> int:
        """Actions of each chunk to run open loop: this setting, else the policy's, else the default."""
        return self.execute_steps or (spec.execute_steps if spec is not None else None) or DEFAULT_EXECUTE_STEPS

    @model_validator(mode="after")
    def _check(self) -> "SimSettings":
        if self.record and self.record_root.exists() and not self.record_root.is_dir():
            raise ValueError(f"record_root {self.record_root} is not a directory")
        return self
