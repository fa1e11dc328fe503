"""Every message that crosses Zenoh, one pydantic model each.

All models forbid unknown fields, hold only finite numbers, bound their arrays and strings, and
carry a header: `schema_version`, `stamp` (sender's clock, s: the wall clock, or sim time for a
service run with `use_sim_time`), `seq` (per-sender counter) and `sender` (service/instance id).
Build them with `Model.now(sender, seq, ...)` or pass the header.
"""

from __future__ import annotations

import time
from typing import Annotated, ClassVar, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StringConstraints, field_validator, model_validator

from .arrays import Array
from .robot import CONTROL_HZ

SCHEMA_VERSION = 1

Name = Annotated[str, StringConstraints(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]
"""Identifier: a service, instance, task, plugin or episode name."""
Text = Annotated[str, StringConstraints(max_length=512)]
"""Free text such as an instruction or a reason."""
Unit = Annotated[float, Field(ge=0.0, le=1.0)]

Direction = Literal["left", "right", "forward", "back", "up", "down"]
"""The six named steering directions, in the robot base frame."""

DIRECTION_VECTORS: dict[str, tuple[float, float, float]] = {
    # DROID base frame: x forward (away from the base), y left, z up.
    "forward": (1.0, 0.0, 0.0),
    "back": (-1.0, 0.0, 0.0),
    "left": (0.0, 1.0, 0.0),
    "right": (0.0, -1.0, 0.0),
    "up": (0.0, 0.0, 1.0),
    "down": (0.0, 0.0, -1.0),
}

MAX_IMAGE_SIDE = 512
MAX_TOKENS = 256
MAX_HORIZON = 64
MAX_ACTION_DIM = 32
MAX_GEOMS = 128
MAX_LINKS = 16

ImageSide = Annotated[int, Field(ge=8, le=MAX_IMAGE_SIDE)]
"""One side of a camera image, in pixels."""
Detail = dict[Annotated[str, StringConstraints(max_length=64)], float | int | str | bool | None]
"""Flat facts about an episode (JSON-able values)."""


class Message(BaseModel):
    """Base of every wire message: strict, frozen, finite, versioned."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, arbitrary_types_allowed=True)

    schema_version: Literal[1] = SCHEMA_VERSION
    stamp: Annotated[float, Field(ge=0.0)]
    seq: Annotated[int, Field(ge=0, lt=2**63)]
    sender: Name

    TYPE: ClassVar[str]

    def __init_subclass__(cls, **kwargs: object) -> None:
        super().__init_subclass__(**kwargs)
        cls.TYPE = cls.__name__

    @classmethod
    def now(cls, sender: str, seq: int, **fields: object) -> Self:
        """Build a message stamped with the current wall-clock time."""
        return cls(stamp=time.time(), seq=seq, sender=sender, **fields)


class RawIntentSample(Message):
    """One sample from an intent plugin: a discrete direction or a continuous velocity."""

    source: Name
    kind: Literal["discrete", "continuous", "release"]
    direction: Direction | None = None
    """For `discrete`: the direction pressed/decoded."""
    confidence: Unit = 1.0
    magnitude: Annotated[float, Field(gt=0.0, le=2.0)] | None = None
    """For `discrete`: the speed (m/s) this press asks for; None: the intent service's default."""
    velocity: Array("float64", (None,), max_len=3) | None = None
    """For `continuous`: a 2-D (x, y) or 3-D velocity in `frame`, in `units`."""
    frame: Literal["base", "screen"] = "base"
    """`base`: robot base frame (x forward, y left, z up). `screen`: cursor (x right, y up)."""
    units: Literal["m/s", "normalized"] = "normalized"
    source_stamp: Annotated[float, Field(ge=0.0)]
    """When the source produced the sample (s, the source's clock)."""

    @model_validator(mode="after")
    def _kind_fields(self) -> Self:
        if self.kind == "discrete" and self.direction is None:
            raise ValueError("a discrete sample needs a direction")
        if self.kind == "continuous":
            if self.velocity is None or self.velocity.shape[0] not in (2, 3):
                raise ValueError("a continuous sample needs a 2-D or 3-D velocity")
        if self.kind != "continuous" and self.velocity is not None:
            raise ValueError(f"a {self.kind} sample carries no velocity")
        if self.kind != "discrete" and self.magnitude is not None:
            raise ValueError(f"a {self.kind} sample carries no magnitude")
        return self


class DirectionIntent(Message):
    """The filtered intent: steer along `vector` at `magnitude` m/s, or (active=False) do not steer."""

    active: bool
    source: Name
    direction: Direction | None = None
    """The named direction, when the intent is one of the six."""
    vector: Array("float64", (3,)) | None = None
    """Unit vector in the robot base frame; present exactly when active."""
    magnitude: Annotated[float, Field(ge=0.0, le=2.0)] = 0.0
    confidence: Unit = 0.0

    @model_validator(mode="after")
    def _active_fields(self) -> Self:
        if self.active:
            if self.vector is None or abs(float(np.linalg.norm(self.vector)) - 1.0) > 1e-6:
                raise ValueError("an active intent needs a unit vector")
            if self.magnitude <= 0.0:
                raise ValueError("an active intent needs a positive magnitude")
        elif self.vector is not None or self.direction is not None:
            raise ValueError("a released intent carries no direction")
        return self


class SteeringTokens(Message):
    """FAST action tokens that steer the policy toward `vector`, valid until `expires`."""

    ids: Array("int64", (None,), max_len=MAX_TOKENS)
    """FAST token ids (the tokenizer's own ids, before any mapping into the policy's vocabulary)."""
    chunk: Array("float64", (None, None), max_len=MAX_HORIZON)
    """The un-normalised H x D action chunk the ids encode (for checks and analysis)."""
    direction: Direction | None = None
    vector: Array("float64", (3,))
    magnitude: Annotated[float, Field(ge=0.0, le=2.0)]
    speed_scale: Annotated[float, Field(ge=0.0, le=1.0)] = 1.0
    """1.0, or less when joint limits forced the whole velocity to be scaled down."""
    q: Array("float64", (7,))
    """Joint positions the Jacobian was taken at."""
    horizon: Annotated[int, Field(ge=1, le=MAX_HORIZON)]
    spec_version: Name
    episode_id: Name | None = None
    expires: Annotated[float, Field(ge=0.0)]
    """Wall-clock time after which the tokens must not be injected."""

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        if self.chunk.shape[0] != self.horizon:
            raise ValueError("chunk rows must equal the horizon")
        if self.expires < self.stamp:
            raise ValueError("tokens expire before they were made")
        return self


class SteeringRelease(Message):
    """The steering intent ended (released, or went quiet): tokens made before `stamp` must not be
    injected any more, even if they have not expired."""

    episode_id: Name | None = None
    reason: Literal["released", "expired"] = "released"


class RobotState(Message):
    """The robot's state at control rate."""

    episode_id: Name | None = None
    step: Annotated[int, Field(ge=0)] = 0
    joint_position: Array("float64", (7,))
    joint_velocity: Array("float64", (7,))
    gripper_position: Unit
    ee_position: Array("float64", (3,))
    ee_quat: Array("float64", (4,))
    """Tool orientation, (w, x, y, z)."""
    progress: Unit = 0.0
    holding: bool = False
    """True while the watchdog holds the arm (no valid fresh chunk)."""
    steered: bool = False
    """The action just executed came from a steered chunk."""
    direction: Direction | None = None
    """The direction that chunk was steered toward (when steered and named)."""


class Observation(Message):
    """What the policy sees: two RGB cameras, proprioception and the instruction."""

    episode_id: Name
    step: Annotated[int, Field(ge=0)]
    exterior_image: Array("uint8", (None, None, 3), max_len=MAX_IMAGE_SIDE)
    wrist_image: Array("uint8", (None, None, 3), max_len=MAX_IMAGE_SIDE)
    joint_position: Array("float64", (7,))
    gripper_position: Unit
    instruction: Text


class ActionChunk(Message):
    """The policy's answer to an observation: H actions, or an invalid chunk with its reason."""

    episode_id: Name
    step: Annotated[int, Field(ge=0)]
    """The observation step this chunk answers."""
    valid: bool
    reason: Text | None = None
    actions: Array("float64", (None, None), max_len=MAX_HORIZON) | None = None
    """H x D actions in the units the spec declares; present exactly when valid."""
    steered: bool = False
    window_start: Annotated[int, Field(ge=0, le=MAX_TOKENS)] = 0
    window_width: Annotated[int, Field(ge=0, le=MAX_TOKENS)] = 0
    direction: Direction | None = None
    spec_version: Name
    decode_ms: Annotated[float, Field(ge=0.0)] = 0.0

    @model_validator(mode="after")
    def _valid_fields(self) -> Self:
        if self.valid and self.actions is None:
            raise ValueError("a valid chunk needs actions")
        if not self.valid and (self.actions is not None or not self.reason):
            raise ValueError("an invalid chunk carries a reason and no actions")
        return self


class NormStats(BaseModel):
    """Per-dimension action statistics; quantile normalisation needs q01/q99, mean_std needs mean/std."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    q01: Array("float64", (None,), max_len=MAX_ACTION_DIM) | None = None
    q99: Array("float64", (None,), max_len=MAX_ACTION_DIM) | None = None
    mean: Array("float64", (None,), max_len=MAX_ACTION_DIM) | None = None
    std: Array("float64", (None,), max_len=MAX_ACTION_DIM) | None = None


class PolicySpec(Message):
    """The policy's action space: everything another service needs to speak its tokens."""

    spec_version: Name
    horizon: Annotated[int, Field(ge=1, le=MAX_HORIZON)]
    action_dim: Annotated[int, Field(ge=1, le=MAX_ACTION_DIM)]
    action_space: Literal["joint_velocity"] = "joint_velocity"
    control_hz: Annotated[float, Field(gt=0.0, le=1000.0)] = CONTROL_HZ
    normalization: Literal["quantile", "mean_std", "identity"]
    stats: NormStats
    tokenizer_files: dict[Annotated[str, StringConstraints(max_length=128)], bytes] = Field(max_length=16)
    """The FAST processor directory, file name -> contents (loadable with `fast.load_blob`)."""
    prompt_format: Text = ""
    image_size: tuple[ImageSide, ImageSide] | None = None
    """(height, width) of the camera images the policy was trained on; the sim renders at this size
    unless told otherwise. None: any size (the policy resizes)."""
    execute_steps: Annotated[int, Field(ge=1, le=MAX_HORIZON)] | None = None
    """Actions of each chunk to run before the next query, when the policy was tuned for a number
    (the sim follows it unless told otherwise). None: the sim's default (DROID: 8)."""

    @model_validator(mode="after")
    def _stats_fit(self) -> Self:
        if self.execute_steps is not None and self.execute_steps > self.horizon:
            raise ValueError(f"execute_steps {self.execute_steps} exceeds the horizon {self.horizon}")
        need = {"quantile": ("q01", "q99"), "mean_std": ("mean", "std"), "identity": ()}[self.normalization]
        for name in need:
            arr = getattr(self.stats, name)
            if arr is None or arr.shape != (self.action_dim,):
                raise ValueError(f"{self.normalization} normalisation needs stats.{name} of length {self.action_dim}")
        return self


class SteeringRule(BaseModel):
    """How the policy injects steering tokens into the window [b, b+w) (docs/policy.md, "Steering rules").

    - `fixed`: the paper's Token Steering: every window position is forced to z~_i.
    - `soft`: window position i is decoded from p(z) * q(z | z~_i)^beta, q a Gaussian kernel (width
      `sigma`, quantised DCT units) on the coefficients a token writes; beta -> inf is `fixed`,
      beta = 0 the free policy.
    - `adaptive`: the policy proposes each window position (w is at most w_max); its token is kept
      where it writes as many coefficients as z~_i with the same signs (a coefficient within
      +-`deadband` counts as zero), else z~_i is forced; with `tau`, the window closes at the first
      kept token the policy is that sure of (entropy < tau).

    Fields that do not apply to `kind` are ignored. Text form: `soft:beta=4,sigma=4` (`parse`, `text`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    kind: Literal["fixed", "soft", "adaptive"] = "fixed"
    beta: Annotated[float, Field(ge=0.0, le=1e9)] = 4.0
    """soft: weight of the steering kernel (0: the free policy; large: the steering token)."""
    sigma: Annotated[float, Field(gt=0.0, le=1e4)] = 4.0
    """soft: how far (quantised DCT units, 1/scale of a normalised coefficient) a coefficient may be from the
    steering token's and still count as near; each coefficient one token writes and the other does not costs
    one sigma."""
    deadband: Annotated[float, Field(ge=0.0, le=1e4)] = 3.0
    """adaptive: a coefficient within +-deadband (quantised DCT units) counts as zero (no motion) when signs
    are compared, so the policy's 1 does not 'agree' with a steering 30, nor a steering -1 disagree with its 0."""
    tau: Annotated[float, Field(ge=0.0, le=100.0)] | None = None
    """adaptive: close the window at the first kept token whose entropy (nats, action range) is below tau;
    None: review every window position."""

    @classmethod
    def parse(cls, text: str) -> Self:
        """`fixed`, `soft:beta=4,sigma=3`, `adaptive:tau=0.5` -> a SteeringRule (ValueError if malformed).
        Parameters are separated by `,` or `;` (the latter fits inside comma-separated lists)."""
        kind, _, rest = text.strip().partition(":")
        params: dict[str, object] = {"kind": kind}
        for item in filter(None, (p.strip() for p in rest.replace(";", ",").split(","))):
            key, eq, value = item.partition("=")
            if not eq or key not in ("beta", "sigma", "deadband", "tau"):
                raise ValueError(f"steering rule {text!r}: expected kind[:beta=..,sigma=..,deadband=..,tau=..], got {item!r}")
            params[key] = None if value == "none" else float(value)
        return cls(**params)

    def text(self) -> str:
        """The short form `parse` reads (only the fields that apply to `kind`)."""
        fields = {"fixed": (), "soft": ("beta", "sigma"), "adaptive": ("deadband", "tau")}[self.kind]
        params = ",".join(f"{k}={getattr(self, k):g}" for k in fields if getattr(self, k) is not None)
        return f"{self.kind}:{params}" if params else self.kind


class DecodeTrace(Message):
    """One decode, token by token: what was generated, what was forced, how sure the model was."""

    episode_id: Name
    step: Annotated[int, Field(ge=0)]
    ids: Array("int64", (None,), max_len=MAX_TOKENS)
    forced: Array("bool", (None,), max_len=MAX_TOKENS)
    entropy_action: Array("float64", (None,), max_len=MAX_TOKENS, allow_nan=True)
    """Entropy (nats) of the model's distribution renormalised over the action-token range; NaN where
    it is undefined (no probability left in that range), never 0, which would read as certainty."""
    entropy_full: Array("float64", (None,), max_len=MAX_TOKENS, allow_nan=True)
    """Entropy (nats) over the whole vocabulary (NaN where undefined)."""
    masked_mass: Array("float64", (None,), max_len=MAX_TOKENS) | None = None
    """Probability mass removed by the grammar constraint at each step."""
    window_start: Annotated[int, Field(ge=0, le=MAX_TOKENS)] = 0
    window_width: Annotated[int, Field(ge=0, le=MAX_TOKENS)] = 0
    """Positions the steering rule acted on (`forced` says which it forced)."""
    rule: SteeringRule | None = None
    """The steering rule of this decode; None when it was not steered."""
    valid: bool
    reason: Text | None = None
    spec_version: Name
    prefill_ms: Annotated[float, Field(ge=0.0)] = 0.0
    per_token_ms: Annotated[float, Field(ge=0.0)] = 0.0
    total_ms: Annotated[float, Field(ge=0.0)] = 0.0

    @model_validator(mode="after")
    def _same_length(self) -> Self:
        n = self.ids.shape[0]
        for name in ("forced", "entropy_action", "entropy_full"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"{name} must have one entry per token")
        if self.masked_mass is not None and self.masked_mass.shape[0] != n:
            raise ValueError("masked_mass must have one entry per token")
        return self


class SteeringControl(Message):
    """Run-time steering settings for the policy."""

    enabled: bool = True
    window_start: Annotated[int, Field(ge=0, le=MAX_TOKENS)] = 0
    window_width: Annotated[int, Field(ge=0, le=MAX_TOKENS)] = 2
    """w: the window's width (`adaptive`: its most positions, w_max)."""
    rule: SteeringRule = SteeringRule()
    """The steering rule (also given in its text form, e.g. `"soft:beta=2;sigma=4"`)."""

    @field_validator("rule", mode="before")
    @classmethod
    def _rule_text(cls, value: object) -> object:
        return SteeringRule.parse(value) if isinstance(value, str) else value


GeomKind = Literal["box", "sphere", "cylinder", "capsule", "ellipsoid"]
"""Primitive shapes a viewer can draw. Sizes follow MuJoCo: box half-extents; sphere radius;
cylinder and capsule (radius, half-length); ellipsoid semi-axes."""


class SceneState(Message):
    """Where the scene's things are, for viewers: primitive geoms with world poses, and the arm's
    link origins from base to tool. Published by the sim at a modest rate (it carries no images)."""

    episode_id: Name | None = None
    step: Annotated[int, Field(ge=0)] = 0
    task: Name | None = None
    names: list[Name] = Field(max_length=MAX_GEOMS)
    """The body each geom belongs to (several geoms may share one)."""
    kinds: list[GeomKind] = Field(max_length=MAX_GEOMS)
    sizes: Array("float64", (None, 3), max_len=MAX_GEOMS)
    positions: Array("float64", (None, 3), max_len=MAX_GEOMS)
    quats: Array("float64", (None, 4), max_len=MAX_GEOMS)
    """World orientation of each geom, (w, x, y, z)."""
    colors: Array("float64", (None, 4), max_len=MAX_GEOMS)
    """RGBA in [0, 1]."""
    links: Array("float64", (None, 3), max_len=MAX_LINKS)
    """The arm's link origins, base first, tool point last (world frame, m)."""

    @model_validator(mode="after")
    def _one_row_per_geom(self) -> Self:
        n = len(self.names)
        if len(self.kinds) != n or any(getattr(self, f).shape[0] != n for f in ("sizes", "positions", "quats", "colors")):
            raise ValueError("names, kinds, sizes, positions, quats and colors need one row per geom")
        if self.colors.size and (self.colors.min() < 0.0 or self.colors.max() > 1.0):
            raise ValueError("colors must lie in [0, 1]")
        return self


class CameraFrames(Message):
    """Both camera images for viewers (the sim publishes them at a modest rate, not every step)."""

    episode_id: Name | None = None
    step: Annotated[int, Field(ge=0)] = 0
    exterior_image: Array("uint8", (None, None, 3), max_len=MAX_IMAGE_SIDE)
    wrist_image: Array("uint8", (None, None, 3), max_len=MAX_IMAGE_SIDE)


class EpisodeCommand(Message):
    """Ask the sim to start, stop or reset an episode."""

    action: Literal["start", "stop", "reset"]
    task: Name | None = None
    seed: Annotated[int, Field(ge=0, lt=2**32)] = 0
    instruction: Text | None = None
    max_steps: Annotated[int, Field(ge=1, le=100_000)] | None = None
    detail: Detail = Field(default_factory=dict, max_length=16)
    """For `start`: notes for whoever follows the episode (e.g. the scripted user's `user`,
    `script`, `magnitude`), copied into its `started` event."""

    @model_validator(mode="after")
    def _start_needs_task(self) -> Self:
        if self.action == "start" and self.task is None:
            raise ValueError("start needs a task")
        return self


class EpisodeEvent(Message):
    """Something that happened to an episode (started, success, timeout, hold, ...)."""

    episode_id: Name
    kind: Literal["started", "success", "timeout", "stopped", "hold", "resumed", "error", "recorded"]
    task: Name | None = None
    seed: Annotated[int, Field(ge=0, lt=2**32)] | None = None
    instruction: Text | None = None
    step: Annotated[int, Field(ge=0)] = 0
    detail: Detail = Field(default_factory=dict, max_length=64)


class SimTime(Message):
    """The simulation's clock. Published by the sim on `keys.clock` after every control step; in
    lockstep mode also the sim's `clock_sync` request, answered with the same time once the
    follower has done everything it does at that time."""

    time: Annotated[float, Field(ge=0.0)]
    """Sim seconds since the sim started (each episode starts on a whole second)."""
    step: Annotated[int, Field(ge=0)] = 0
    """Control steps of the current episode at this time."""
    episode_id: Name | None = None


class UserGoal(Message):
    """Where a simulated user would steer now: the task's hint for the oracle plugin (never a judge)."""

    episode_id: Name
    step: Annotated[int, Field(ge=0)] = 0
    goal: Array("float64", (3,)) | None = None
    """Tool position to steer toward (m, base frame); None: a user would let the policy act."""
    reason: Text = ""


class ServiceHealth(Message):
    """A service's heartbeat: state, counters and where it listens."""

    service: Name
    instance: Name
    state: Literal["starting", "ok", "degraded", "stopping"]
    uptime_s: Annotated[float, Field(ge=0.0)]
    counters: dict[Annotated[str, StringConstraints(max_length=64)], Annotated[int, Field(ge=0)]] = Field(
        default_factory=dict, max_length=128
    )
    listen: list[Annotated[str, StringConstraints(max_length=256)]] = Field(default_factory=list, max_length=16)
    keys: list[Annotated[str, StringConstraints(max_length=256)]] = Field(default_factory=list, max_length=64)
    """Key expressions the service subscribes to (where a malformed put is rejected)."""
    served: list[Annotated[str, StringConstraints(max_length=256)]] = Field(default_factory=list, max_length=64)
    """Key expressions the service answers queries on (where a malformed query is rejected)."""
    detail: Text = ""


class LauncherCommand(Message):
    """Ask the launcher of a local deployment (`tokensteer up`) to restart one of its processes."""

    action: Literal["restart"]
    service: Name
    """A service name from compose.yaml, or `router`."""


class LauncherEvent(Message):
    """What the launcher did: its answer to a LauncherCommand."""

    service: Name
    kind: Literal["restarted"]
    pid: Annotated[int, Field(ge=1)]
    seconds: Annotated[float, Field(ge=0.0)]
    """From the request until the restarted process was alive again."""


MESSAGE_TYPES: tuple[type[Message], ...] = (
    RawIntentSample,
    DirectionIntent,
    SteeringTokens,
    SteeringRelease,
    RobotState,
    Observation,
    ActionChunk,
    PolicySpec,
    DecodeTrace,
    SteeringControl,
    EpisodeCommand,
    EpisodeEvent,
    SimTime,
    UserGoal,
    ServiceHealth,
    SceneState,
    CameraFrames,
    LauncherCommand,
    LauncherEvent,
)
"""Every wire message; the codec refuses any other."""
