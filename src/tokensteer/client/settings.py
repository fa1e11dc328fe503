"""What a deployment runs, as typed settings, and every deadline a client waits by (defined once).

A field left None keeps the service's own setting (compose.yaml's, else the service default);
`client.environment` is the one place these become the services' environment variables.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from tokensteer_policy.policy_dir import PolicyDir
from tokensteer_proto.settings import startup_timeout_s

# ----- deadlines and limits: the one default of each ------------------------------------------
COMMAND_TIMEOUT_S = 60.0
"""An episode command (start, stop) to the sim: its reply (a loaded machine is slow to reset a scene)."""
SPEC_TIMEOUT_S = 120.0
"""Until the policy answers its spec (it loads torch and the checkpoint first)."""
SPEC_QUERY_TIMEOUT_S = 5.0
"""One spec query inside that wait."""
READY_TIMEOUT_S = 60.0
"""After the start: until every service's heartbeat says `ok` (kinematics: it has the policy's spec)."""
TRACE_SETTLE_S = 1.5
"""After an episode's end: how long to wait for its last decode traces (the policy publishes a
trace on its next tick, within 0.1 s on an idle machine)."""
END_KINDS = ("success", "timeout", "stopped", "error")
"""Episode events that end an episode."""


def default_startup_timeout_s() -> float:
    """Seconds for every service to come up: `TOKENSTEER_STARTUP_TIMEOUT_S`, default 300 (the
    launcher's own default, so `up`, `demo`, `steer`, the experiments and the benchmarks agree)."""
    return startup_timeout_s()


def episode_deadline_s(max_steps: int) -> float:
    """How long a client waits for an episode of at most `max_steps` steps to end: a minute or two
    to start, and one second a step (a 15 Hz step takes 1/15 s; a loaded CPU's decode, far more)."""
    return 120.0 + max_steps * 1.0


# ----- what each service runs -----------------------------------------------------------------
@dataclass(frozen=True)
class IntentSetup:
    """The intent service: which plugins feed it, with what options."""

    plugins: tuple[str, ...] | None = None
    """Plugins to load, by entry-point name (None: compose's)."""
    plugin_options: dict[str, dict[str, Any]] | None = None
    """Options per plugin (`TOKENSTEER_PLUGIN_OPTIONS`)."""
    magnitude: float | None = None
    """Steering speed (m/s) of a discrete intent, such as a key press."""


@dataclass(frozen=True)
class Sampling:
    """How the policy picks free tokens (None everywhere: greedy, the service default)."""

    mode: Literal["greedy", "sample"] = "sample"
    first: int | None = None
    """Sample only each chunk's first this-many action tokens, greedy after."""
    chunks: int | None = None
    """Sample only each episode's first this-many chunks, greedy after."""
    seed: int | None = None


@dataclass(frozen=True)
class PolicySetup:
    """The policy service: which model, which default steering window, how it decodes."""

    policy: PolicyDir | None = None
    """A trained policy directory; None: the shipped embedded policy (the tiny random one where
    none is shipped, and then the deployment says so)."""
    tiny: bool = False
    """Serve the randomly initialised tiny π0-FAST (tests: a fast start, meaningless motion)."""
    window_start: int | None = None
    window_width: int | None = None
    execute_steps: int | None = None
    """Actions of each chunk the sim should run, announced in the spec; None: the policy's own
    (a policy directory built by this project runs as the embedded one does)."""
    sampling: Sampling | None = None
    infer_max_wait_s: float | None = None
    """A query that waited longer than this for the decoder is refused (the service's 0.3 s)."""
    batch_window_s: float | None = None
    """Decode queries of different episodes together, collecting this long (None: the service's 0,
    one at a time, for one robot; `MANY_ROBOTS_BATCH_WINDOW_S` when the deployment has several)."""

    def __post_init__(self) -> None:
        if self.tiny and self.policy is not None:
            raise ValueError("choose a policy directory or the tiny random policy, not both")
        if self.policy is not None:
            self.policy.check()


@dataclass(frozen=True)
class SimSetup:
    """The sim service."""

    real_time: bool | None = None
    """15 Hz on the wall clock (True) or as fast as possible (False)."""
    record_root: Path | None = None
    """Record every episode as a LeRobotDataset under this directory (None: the sim's setting)."""
    record: bool | None = None
    """Record episodes (implied by `record_root`)."""
    execute_steps: int | None = None
    """Actions of each chunk to run before the next query, over the policy's spec."""
    interrupt_on_steering: bool | None = None
    """A steering change drops the rest of the open-loop chunk (interactive steering)."""
    max_steps: int | None = None
    """Episode limit when a start command sets none."""
    chunk_timeout_s: float | None = None
    """The chunk deadline: past it without a valid chunk, the arm holds."""
    policy_spec_timeout_s: float | None = None
    camera_size: int | None = None
    """Square camera resolution (None: the policy's training size)."""
    view_hz: float | None = None
    """Rate of the scene and camera streams for viewers (0: none)."""
    view_size: int | None = None


@dataclass(frozen=True)
class ViewSetup:
    """`tokensteer view` as one more process of the deployment."""

    viewer: str = "auto"
    grpc_port: int = 9876
    web_port: int = 9090
    save_dir: Path | None = None


SERVICES = ("kinematics", "intent", "policy", "sim")
"""The deployment's services (compose.yaml's), in start order."""
MANY_ROBOTS_BATCH_WINDOW_S = 0.005
"""The policy's collection window when one policy serves several robots (batched decoding pays from
a few rows; for one robot it only costs, docs/batching.md)."""
ROBOT_SERVICES = ("kinematics", "intent", "sim")
"""The services each robot has its own of (one policy serves every robot): robot 0's are named as
compose names them, robot i's `<name>-<i>`, and run with `TOKENSTEER_ROBOT=i`."""


def robot_instance(service: str, robot: int) -> str:
    """The process (instance) name of a robot's own service: `sim`, `sim-1`, ..."""
    return service if robot == 0 else f"{service}-{robot}"


@dataclass(frozen=True)
class DeploymentSettings:
    """A deployment to start here (default) or to join (`connect` and `namespace`)."""

    intent: IntentSetup = field(default_factory=IntentSetup)
    policy: PolicySetup = field(default_factory=PolicySetup)
    sim: SimSetup = field(default_factory=SimSetup)
    view: ViewSetup | None = None
    """Also start the live view."""
    only: tuple[str, ...] | None = None
    """Start only these services of compose.yaml (None: all of them)."""
    sim_time: bool = False
    """Every service on the sim's clock and the sim in lockstep: a fast run that is the same run."""
    namespace: str | None = None
    """The deployment's namespace (None: a fresh `<prefix>-<random>`)."""
    prefix: str = "ts"
    startup_timeout_s: float | None = None
    """None: `default_startup_timeout_s()`."""
    state_file: Path | None = None
    """Where to write the RunState once everything is up (`tokensteer status` and `down` read it)."""
    connect: tuple[str, ...] | None = None
    """Join the router at these endpoints instead of starting anything (needs `namespace`)."""
    robots: int = 1
    """Robots driven by one policy service: each its own sim, intent and kinematics
    (`ROBOT_SERVICES`), addressed as robot "0" .. "<robots - 1>" in the keys."""

    def __post_init__(self) -> None:
        if self.connect and not self.namespace:
            raise ValueError("joining a deployment (connect) needs its namespace")
        if not 1 <= self.robots <= 64:
            raise ValueError(f"robots must be 1..64, not {self.robots}")

    @property
    def services(self) -> tuple[str, ...]:
        """The services this deployment runs (`SERVICES`, those of `only`)."""
        return tuple(n for n in SERVICES if self.only is None or n in self.only)

    @property
    def instances(self) -> tuple[str, ...]:
        """The processes this deployment runs, one per robot for each robot service."""
        return tuple(robot_instance(n, r) if n in ROBOT_SERVICES else n for n in self.services
                     for r in range(self.robots if n in ROBOT_SERVICES else 1))

    @property
    def joined(self) -> bool:
        return bool(self.connect)

    @property
    def startup_deadline_s(self) -> float:
        return self.startup_timeout_s if self.startup_timeout_s is not None else default_startup_timeout_s()
